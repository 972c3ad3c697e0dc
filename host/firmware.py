"""Import the firmware's own modules under CPython (one implementation of the control law)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware"
SHIM = Path(__file__).resolve().parent / "mpshim"


def use_firmware() -> None:
    """Make `core.*` and `drivers.*` importable, with the `micropython` shim."""
    for p in (str(SHIM), str(FIRMWARE)):
        if p not in sys.path:
            sys.path.insert(0, p)


use_firmware()
