"""Fault codes: one bit each, so a telemetry word carries every active fault.

SAFE_MASK faults force the safe state (docs/safety.md); the others are recorded and
counted only. LATCHED faults never clear on their own: they mean a part of the device
cannot be trusted any more (a sensor, the configuration), and only a restart after the
clinic's repair clears them.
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
LOADCELL_STUCK = const(0x0800)
ENCODER = const(0x1000)
BUTTON_STUCK = const(0x2000)
WATCHDOG = const(0x4000)  # the previous run ended in a watchdog reset
EMG_RATE = const(0x8000)  # EMG frames far from 50 Hz: the features and filter mistimed

SAFE_MASK = const(0xBA3F)
LATCHED = const(0x1A00)  # CONFIG | LOADCELL_STUCK | ENCODER
LOADCELL_BAD = const(0x0806)  # the force reading cannot be trusted now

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
    (LOADCELL_STUCK, "LOADCELL_STUCK"),
    (ENCODER, "ENCODER"),
    (BUTTON_STUCK, "BUTTON_STUCK"),
    (WATCHDOG, "WATCHDOG"),
    (EMG_RATE, "EMG_RATE"),
)


def name(code):
    for bit, label in NAMES:
        if bit == code:
            return label
    return "F%04x" % code


def names(mask):
    return [label for bit, label in NAMES if mask & bit]
