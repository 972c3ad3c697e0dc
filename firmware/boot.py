# Frozen into the shipping image (firmware/manifest.py): a frozen boot.py and main.py run
# before any file of the same name on the flash filesystem, so nothing written to the flash
# (by mpremote in maintenance mode, or by anyone else) runs at boot as source.
import micropython

micropython.kbd_intr(-1)  # no Ctrl-C into a REPL during boot either
