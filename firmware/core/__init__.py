"""The hardware-independent firmware core (runs unchanged under MicroPython and CPython)."""
import sys


def unload(name):
    """Forget a module imported for one job, so that its code can be collected."""
    sys.modules.pop(name, None)
    pkg, _, attr = name.rpartition(".")
    parent = sys.modules.get(pkg)
    if parent is not None and attr in parent.__dict__:
        delattr(parent, attr)
