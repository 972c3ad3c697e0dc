"""Board profiles and the budgets the tests enforce (DESIGN.md, "Hardware abstraction")."""

# "forest": the largest random forest the host trains for the board (trees, depth per
# tree, nodes over the whole forest). For the m2cgen .mpy backend: its import
# needs one contiguous block for the generated code, ~10 bytes per node, beside the app's
# live heap. Measured in HIL at the profile heap on forests grown from 36k frames, with the
# app of f81f3e2 (~70 KB live): esp32s3 loaded 1430 nodes and refused 1730 (10 trees,
# depth 8); esp32 refused some forests of 93 nodes and loaded 62. With the BLE app of
# 224ab51 the m2cgen package holds ~46 B per node in the unix port: 790 nodes 37 KB,
# 890 nodes 40 KB, 1000 nodes 44 KB (over model_ram), so esp32s3 gets 800; esp32 keeps
# a token forest (62 nodes, ~4 KB). Issue 10 sizes esp32s3 for the compact backend
# (forest.bin, core/forest.py): it holds ~7.2 B per node in the 64-bit unix port (a
# 64-tree forest of 5080 nodes: 36.6 KB of the 40 KB model_ram), so esp32s3 gets 5000
# nodes, 64 trees, depth 16, and the export ships compact past m2cgen's reach; training
# chooses the size inside these limits by cross-validation (host/training.py).
# "model_ram": what the model package may hold once loaded (codegen/budget.py measures it
# in the unix port at "heap" and refuses more): the heap less the app's live peak, its
# garbage between collections and the contiguous blocks a load needs. The m2cgen figures
# above put esp32s3's limit between ~44 KB (1430 nodes, loaded) and ~54 KB (1730, refused).
PROFILES = {
    "esp32s3": {"heap": 192 * 1024, "flash": 512 * 1024, "model_ram": 40 * 1024,
                "forest": {"trees": 64, "depth": 16, "nodes": 5000}},
    "esp32": {"heap": 96 * 1024, "flash": 256 * 1024, "model_ram": 12 * 1024,
              "forest": {"trees": 2, "depth": 4, "nodes": 62}},
}
