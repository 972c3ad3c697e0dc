"""The telemetry record's feature block in viper: eight clamped u16 in one native call.

Native code, like core.frames_viper (mpy-cross -march for the board); core.telemetry falls
back to bytecode when this module is missing. Same bytes as core.telemetry._features
(see there). Only MicroPython runs this.
"""
import micropython
from micropython import const

_N = const(8)  # core.telemetry.FORMAT's 8H: one per EMG channel


# heap-locked in tests/mp/telemetry_cases.py (through core.telemetry.Telemetry.pack)
@micropython.viper
def features(buf, at: int, f):
    """f[0..7] as little-endian u16 at buf[at:], each clamped to 0..65535."""
    p = ptr8(buf)  # noqa: F821  (viper builtins)
    i = 0
    while i < _N:
        v = int(f[i])  # f: core.features' array("l"), machine words
        if v < 0:
            v = 0
        elif v > 0xFFFF:
            v = 0xFFFF
        p[at] = v
        p[at + 1] = v >> 8
        at += 2
        i += 1
