# Frozen into the image (firmware/manifest.py): the port runs a frozen boot.py and main.py
# in place of any file of the same name on the flash, so nothing written to the flash (by
# mpremote in maintenance mode, or by anyone else) runs at boot as source.
try:  # the first statement: an exception (Ctrl-C included) from here on never reaches a REPL
    import sys

    # Only the image's own modules. MicroPython searches sys.path in order and its default
    # is ['', '.frozen', '/lib']: the flash's root first, where a board.py, core/ or
    # drivers/ written by anyone would shadow the frozen firmware (REVIEW11 R11-1). The
    # model package is imported by core.modelpkg from its own folder, by explicit path.
    sys.path[:] = [".frozen"]
    import micropython

    micropython.kbd_intr(-1)  # Ctrl-C is a data byte, not the REPL's break key
except BaseException:
    import machine

    machine.reset()
