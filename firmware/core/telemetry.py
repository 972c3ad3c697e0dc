"""Telemetry record, one per EMG frame, packed into a preallocated buffer.

    u32 t_us (device ticks)   u32 frame      u16 p_open (permille)
    u16 p_open2 (2x median)   u8 command     u8 mode     u16 faults
    i16 x (0.01 mm)           i16 force (0.1 N)          i16 duty
    u16 link rejects (unauthenticated + replayed + malformed)  u16 corrupt frames
    u16 x 8 the frame's features psi_t (what the host records to train on)

The control step keeps position and force in the sensors' counts (core.tendon,
core.safety); `pack` scales them to the record's units with integers only (truncated
towards zero), so a frame's record allocates nothing.
"""
import struct

from micropython import const

FORMAT = "<IIHHBBHhhhHH8H"
SIZE = struct.calcsize(FORMAT)
_SHIFT = const(14)  # fixed point of the position scale


class Telemetry:
    def __init__(self, counts_per_mm, counts_per_n):
        self.buf = bytearray(SIZE)
        self._x_scale = round(100 * (1 << _SHIFT) / counts_per_mm)  # 0.01 mm per count
        self._cpn = round(counts_per_n)  # whole counts per N: 0.1 N needs no finer

    # heap-locked in tests/mp/alloc_cases.py
    def pack(self, t, frame, p_open, p_open2, command, mode, active, x_counts, force_counts,
             duty, rejects, corrupt, f):
        xq = x_counts * self._x_scale
        x = xq >> _SHIFT if xq >= 0 else -(-xq >> _SHIFT)
        fq = force_counts * 10
        force = fq // self._cpn if fq >= 0 else -(-fq // self._cpn)
        struct.pack_into(
            FORMAT, self.buf, 0, t, frame, p_open, p_open2, command, mode, active,
            _i16(x), _i16(force), duty, rejects & 0xFFFF, corrupt & 0xFFFF,
            _u16(f[0]), _u16(f[1]), _u16(f[2]), _u16(f[3]),
            _u16(f[4]), _u16(f[5]), _u16(f[6]), _u16(f[7]),
        )
        return self.buf


def unpack(rec):
    return struct.unpack(FORMAT, rec)


def _i16(v):
    return -32768 if v < -32768 else (32767 if v > 32767 else v)


def _u16(v):
    return 0 if v < 0 else (65535 if v > 65535 else v)
