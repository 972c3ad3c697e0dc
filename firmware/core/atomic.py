"""Atomic small-file replacement: write beside, read back, rename over.

LittleFS (the ESP32 port's filesystem) and POSIX both rename atomically, so a power cut
leaves either the old file or the new one, never a torn mix. A write that reads back
wrong (a full or failing flash) is removed and raises OSError: the old file stays.

A flash write stalls the ESP32-S3's CPU (a sector erase up to 400 ms) while the PWM keeps
its duty: `before_write` (the app's, core.app) is called first and stops the motor.
"""
import os


def _nothing():
    pass


before_write = _nothing  # called before each write (it must not raise)


def write(path, data):
    before_write()
    tmp = path + ".new"
    try:
        with open(tmp, "wb") as f:
            n = f.write(data)
        if n is not None and n != len(data):
            raise OSError(28)  # ENOSPC: short write
        with open(tmp, "rb") as f:
            back = f.read()
        if back != data:
            raise OSError(5)  # EIO: the flash did not keep what was written
        os.rename(tmp, path)
    except OSError:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
