"""Board profiles and the budgets the tests enforce (DESIGN.md, "Hardware abstraction")."""

# "forest": the largest random forest the host trains for the board (trees, depth per
# tree, nodes over the whole forest), sized for today's m2cgen .mpy backend: importing it
# needs one contiguous block for the generated code, ~10 bytes per node, beside the
# app's ~70 KB live heap. Measured in HIL at the profile heap on forests grown from 36k
# frames: esp32s3 loaded 1430 nodes and refused 1730 (10 trees, depth 8), so 1100 leaves
# margin; esp32 refused some forests of 93 nodes and loaded 62, so it gets a token forest.
# The flat-array backend (issue 4) will lift these.
# "model_ram": what the model package may hold once loaded (codegen/budget.py measures it
# in the unix port at "heap" and refuses more): the heap less the app's live peak, its
# garbage between collections and the contiguous blocks a load needs. The m2cgen figures
# above put esp32s3's limit between ~44 KB (1430 nodes, loaded) and ~54 KB (1730, refused).
PROFILES = {
    "esp32s3": {"heap": 192 * 1024, "flash": 512 * 1024, "model_ram": 40 * 1024,
                "forest": {"trees": 10, "depth": 8, "nodes": 1100}},
    "esp32": {"heap": 96 * 1024, "flash": 256 * 1024, "model_ram": 12 * 1024,
              "forest": {"trees": 2, "depth": 4, "nodes": 62}},
}
