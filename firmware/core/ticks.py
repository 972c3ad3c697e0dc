"""Wrapping tick arithmetic, as MicroPython's time.ticks_diff/ticks_add (period 2**30).

Written out here so the core runs the same under CPython and so the emulator's wrap is
the device's wrap.
"""
from micropython import const

PERIOD = const(0x40000000)
_MASK = const(0x3FFFFFFF)
_HALF = const(0x20000000)


def diff(a, b):
    """Signed a - b, valid while the two are less than half a period apart."""
    return ((a - b + _HALF) & _MASK) - _HALF


def add(t, delta):
    return (t + delta) & _MASK
