"""Telemetry record, one per EMG frame, packed into a preallocated buffer.

    u32 t_us (device ticks)   u32 frame      u16 p_open (permille)
    u16 p_open2 (2x median)   u8 command     u8 mode     u16 faults
    i16 x (0.01 mm)           i16 force (0.1 N)          i16 duty
    u16 link rejects (unauthenticated + replayed + malformed)  u16 corrupt frames
    u16 x 8 the frame's features psi_t (what the host records to train on)

The control step keeps position and force in the sensors' counts (core.tendon,
core.safety); `pack` scales them to the record's units with integers only (truncated
towards zero), so a frame's record allocates nothing. The features go in through
core.telemetry_viper where the image has it: eight clamps and eight more arguments to
struct cost as much as the rest of the record.
"""
import struct
import sys

from micropython import const

_HEAD = "<IIHHBBHhhhHH"  # everything before the features
FORMAT = _HEAD + "8H"
SIZE = struct.calcsize(FORMAT)
_FEATURES_AT = struct.calcsize(_HEAD)
_SHIFT = const(14)  # fixed point of the position scale


# heap-locked in tests/mp/telemetry_cases.py (the path of an image without native code)
def _features(buf, at, f):
    """f[0..7] as little-endian u16 at buf[at:], each clamped to 0..65535."""
    for i in range(8):
        v = f[i]
        v = 0 if v < 0 else (65535 if v > 65535 else v)
        buf[at] = v & 0xFF
        buf[at + 1] = v >> 8
        at += 2


def _fast():
    """core.telemetry_viper.features on MicroPython where the image has it, else None."""
    if sys.implementation.name != "micropython":
        return None
    try:
        from core.telemetry_viper import features
    except Exception:  # not in this image, or native code for another architecture
        return None
    return features


_features_fast = _fast()
_put_features = _features if _features_fast is None else _features_fast


class Telemetry:
    def __init__(self, counts_per_mm, counts_per_n):
        self.buf = bytearray(SIZE)
        self._x_scale = round(100 * (1 << _SHIFT) / counts_per_mm)  # 0.01 mm per count
        self._cpn = round(counts_per_n)  # whole counts per N: 0.1 N needs no finer

    # heap-locked in tests/mp/telemetry_cases.py and tests/mp/alloc_cases.py
    def pack(self, t, frame, p_open, p_open2, command, mode, active, x_counts, force_counts,
             duty, rejects, corrupt, f):
        xq = x_counts * self._x_scale
        x = xq >> _SHIFT if xq >= 0 else -(-xq >> _SHIFT)
        fq = force_counts * 10
        force = fq // self._cpn if fq >= 0 else -(-fq // self._cpn)
        buf = self.buf
        struct.pack_into(
            _HEAD, buf, 0, t, frame, p_open, p_open2, command, mode, active,
            -32768 if x < -32768 else (32767 if x > 32767 else x),
            -32768 if force < -32768 else (32767 if force > 32767 else force),
            duty, rejects & 0xFFFF, corrupt & 0xFFFF,
        )
        _put_features(buf, _FEATURES_AT, f)
        return buf


def unpack(rec):
    return struct.unpack(FORMAT, rec)
