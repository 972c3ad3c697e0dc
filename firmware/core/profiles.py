"""Board profiles and the budgets the tests enforce (DESIGN.md, "Hardware abstraction")."""

# Measured on the device's MicroPython (v1.28.0, 32-bit unix port, firmware frozen in:
# codegen/unixport.py), in HIL at the profile heap, replaying session 12345-1:
#   the app with its BLE central, GATT server and host link holds ~27 KB live;
#   compact forests (core/forest.py, internal nodes only) hold 3.7 KB (10 trees of depth
#   8, 650 nodes) and 8.2 KB (30 x 8, 1892 nodes), and allocate nothing per frame;
#   m2cgen's .mpy holds 13.5 KB (10 x 8) and 35.9 KB (30 x 8), and allocates 2.2 KB and
#   6.6 KB of floats and lists per frame (50 frames/s: 110-330 KB of garbage a second).
# "model_ram": what the model package may hold once loaded (codegen/budget.py measures it
# at "heap" and refuses more). esp32s3: half the heap less the app, so app + model stay
# below half of it, the rest for garbage between collections and the contiguous block an
# m2cgen import needs. esp32: 12 KB is every compact forest of the "forest" limits with
# room, and keeps m2cgen out: its per-frame garbage has no room beside the app in 96 KiB.
# "forest": the largest random forest the host trains for the board (trees, depth per
# tree, nodes over the whole forest); training chooses the size inside these limits by
# cross-validation (host/training.py) and export picks the backend (m2cgen where it fits
# "model_ram", the compact forest past it; tests/test_thresholds.py grows a forest to the
# limits and boots it at the profile's heap). esp32s3 (issue 10): sized for the compact
# backend, 64 trees, depth 16, 5000 nodes (~4.3 B per node by the figures above: ~21 KB,
# a third of model_ram); esp32 a token forest, as its real models (the demo's 10 x 8 and
# up to 30 x 8) go through the compact backend.
PROFILES = {
    "esp32s3": {"heap": 192 * 1024, "flash": 512 * 1024, "model_ram": 64 * 1024,
                "forest": {"trees": 64, "depth": 16, "nodes": 5000}},
    "esp32": {"heap": 96 * 1024, "flash": 256 * 1024, "model_ram": 12 * 1024,
              "forest": {"trees": 2, "depth": 4, "nodes": 62}},
}
