"""Fault codes: one bit each, so a telemetry word carries every active fault.

SAFE_MASK faults force the safe state; the others are recorded and counted only.
"""
from micropython import const

FORCE_HARD = const(0x0001)
LOADCELL_SILENT = const(0x0002)
LOADCELL_RANGE = const(0x0004)
STALL = const(0x0008)
EMG_TIMEOUT = const(0x0010)
EXCEPTION = const(0x0020)
MODEL = const(0x0040)
BAD_PAYLOAD = const(0x0080)
RING_OVERFLOW = const(0x0100)
CONFIG = const(0x0200)
OVERRUN = const(0x0400)

SAFE_MASK = const(0x003F)

NAMES = (
    (FORCE_HARD, "FORCE_HARD"),
    (LOADCELL_SILENT, "LOADCELL_SILENT"),
    (LOADCELL_RANGE, "LOADCELL_RANGE"),
    (STALL, "STALL"),
    (EMG_TIMEOUT, "EMG_TIMEOUT"),
    (EXCEPTION, "EXCEPTION"),
    (MODEL, "MODEL"),
    (BAD_PAYLOAD, "BAD_PAYLOAD"),
    (RING_OVERFLOW, "RING_OVERFLOW"),
    (CONFIG, "CONFIG"),
    (OVERRUN, "OVERRUN"),
)


def name(code):
    for bit, label in NAMES:
        if bit == code:
            return label
    return "F%04x" % code


def names(mask):
    return [label for bit, label in NAMES if mask & bit]
