"""Myo armband facts and payload decoding (DESIGN.md, "Myo armband facts").

Decoders write into caller-owned arrays and return a status code instead of raising, so
a corrupt notification costs a counter increment, not an exception in the control task.
"""
from micropython import const

EMG_FILTERED = const(0x01)  # ~50 Hz, 8 x uint16 envelope + status byte, on 0x0104
EMG_RAW = const(0x03)  # 200 Hz, 2 samples x 8 int8 per notification, on 0x0105..0x0405

FILTERED_LEN = const(17)
RAW_LEN = const(16)
CHANNELS = const(8)

OK = const(0)
TRUNCATED = const(1)
OVERSIZE = const(2)

UUID_BASE = "d506%04x-a904-deb9-4748-2c7f4a124842"
CONTROL_SERVICE = const(0x0001)
COMMAND_CHAR = const(0x0401)
FIRMWARE_CHAR = const(0x0201)
FV_SERVICE = const(0x0004)
FV_CHAR = const(0x0104)
EMG_SERVICE = const(0x0005)
EMG_CHARS = (0x0105, 0x0205, 0x0305, 0x0405)

CMD_SET_MODE = const(0x01)
CMD_VIBRATE = const(0x03)
CMD_SLEEP_MODE = const(0x09)
CMD_UNLOCK = const(0x0A)


def rate_hz(mode):
    return 200 if mode == EMG_RAW else 50


def check_length(n, expected):
    if n < expected:
        return TRUNCATED
    if n > expected:
        return OVERSIZE
    return OK


# heap-locked in tests/mp/alloc_cases.py
def decode_filtered(buf, n, out):
    """Mode 0x01 payload -> out[0..7] (uint16 little-endian envelopes)."""
    status = check_length(n, FILTERED_LEN)
    if status:
        return status
    for c in range(CHANNELS):
        out[c] = buf[2 * c] | (buf[2 * c + 1] << 8)
    return OK


# heap-locked in tests/mp/alloc_cases.py
def decode_raw(buf, n, first, second):
    """Mode 0x03 payload -> two consecutive samples of 8 signed bytes."""
    status = check_length(n, RAW_LEN)
    if status:
        return status
    for c in range(CHANNELS):
        a = buf[c]
        b = buf[CHANNELS + c]
        first[c] = a - 256 if a > 127 else a
        second[c] = b - 256 if b > 127 else b
    return OK


def encode_filtered(values, status=0):
    """Inverse of decode_filtered (used by the emulated armband and by tests)."""
    out = bytearray(FILTERED_LEN)
    for c in range(CHANNELS):
        v = values[c]
        out[2 * c] = v & 0xFF
        out[2 * c + 1] = (v >> 8) & 0xFF
    out[16] = status
    return out


def encode_raw(first, second):
    out = bytearray(RAW_LEN)
    for c in range(CHANNELS):
        out[c] = first[c] & 0xFF
        out[CHANNELS + c] = second[c] & 0xFF
    return out


def set_mode_command(emg_mode, imu_mode=0, classifier_mode=0):
    return bytes((CMD_SET_MODE, 3, emg_mode, imu_mode, classifier_mode))
