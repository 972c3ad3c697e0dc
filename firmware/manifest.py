# Freeze manifest of the firmware (MicroPython's manifest format, read by the port's build:
# `make FROZEN_MANIFEST=.../firmware/manifest.py`). A product image carries the application
# as frozen bytecode in flash: its code costs no heap, only its objects do, and the flash
# filesystem then holds just main.py, config.json and the model package (which stays
# replaceable without rebuilding the firmware).
#
#   esp32 port, ESP32_GENERIC_S3:  the shipping board (board="esp32s3", the default)
#   unix port, 32-bit:             the emulator's interpreter (hil/mp/manifest.py, board="emu")
options.defaults(board="esp32s3")

if options.board == "esp32s3":
    # the esp32 port's own frozen modules (neopixel, ...): a FROZEN_MANIFEST replaces them
    include("$(PORT_DIR)/boards/manifest.py")
# the port runs a frozen boot.py and main.py in place of the filesystem's: no source on the
# flash runs at boot, and both pin sys.path to the frozen modules (the emulator's rig runs
# the frozen two the same way, hil/rig.py BOOT)
module("boot.py")
module("main.py")

package("core")
package("drivers")
package("boards", files=[options.board + ".py"])
# `import board` (main.py) must find the chosen board; a manifest cannot rename a file, so
# a one-line module per board re-exports it
module("board.py", base_path="frozen/" + options.board)
