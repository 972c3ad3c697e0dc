# Boot entry, frozen into the image (firmware/manifest.py): the port runs it in place of any
# main.py on the flash. The board module (frozen as `board`), then the application forever.
try:  # the first statement: an exception (Ctrl-C included) from here on never reaches a REPL
    import sys

    # Only the image's own modules, whatever boot.py left (REVIEW11 R11-1): the default
    # sys.path searches the flash's root first, where a board.py, core/ or drivers/ written
    # to the flash would shadow the frozen firmware and run as source at every boot. The
    # model package is imported by core.modelpkg from its own folder, by explicit path.
    sys.path[:] = [".frozen"]
    import micropython

    # Ctrl-C is a data byte from here on, not the REPL's break key: a shipping device has
    # no REPL (maintenance mode hands it back: boards/*.repl)
    micropython.kbd_intr(-1)
    try:
        import core  # noqa: F401  # frozen in this image?
    except ImportError:  # a MicroPython with nothing frozen in: the image is on the flash
        sys.path[:] = ["", "/lib"]
    import board

    from core import app

    app.run(board.Board())  # returns only to hand the REPL over (maintenance mode)
except BaseException as e:
    # Anything that escapes (an exception in Board(), App(), start(), App.run's re-raise, a
    # Ctrl-C that came before kbd_intr): the safe state and a reset, never the REPL the port
    # would drop into after main.py (REVIEW11 R11-10). board.reset: motor off, clutch open,
    # the reason on the console, then machine.reset(), whose pins float to the same state.
    try:
        import board

        board.reset(e)
    except SystemExit:  # the emulator's reset: its process ends, the rig powers it again
        raise
    except BaseException:
        pass
    import machine

    machine.reset()
