"""Atomic small-file replacement: write beside, read back, rename over.

LittleFS (the ESP32 port's filesystem) and POSIX both rename atomically, so a power cut
leaves either the old file or the new one, never a torn mix. A write that reads back
wrong (a full or failing flash) is removed and raises OSError: the old file stays.
"""
import os


def write(path, data):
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
