"""Host-link framing in viper: the table-driven CRC-16 and the frame encoder of core.frames.

Native code, like core.forest_viper (mpy-cross -march for the board); core.frames falls
back to its bytecode functions when this module is missing. Same wire bytes as
core.frames.crc16 and core.frames.encode (see there). Only MicroPython runs this.
"""
import micropython
from micropython import const

_MAX_BODY = const(250)  # core.frames.MAX_BODY, repeated: core.frames imports this module


# heap-locked in tests/mp/frames_cases.py
@micropython.viper
def crc16(buf, n: int, crc: int, table) -> int:
    p = ptr8(buf)  # noqa: F821  (viper builtins)
    t = ptr16(table)  # noqa: F821
    i = 0
    while i < n:
        crc = ((crc << 8) ^ int(t[((crc >> 8) ^ int(p[i])) & 0xFF])) & 0xFFFF
        i += 1
    return crc


def encoder(table):
    """core.frames.encode as one native call, made once at import (it allocates its
    closure): the CRC walks each byte as COBS copies it, and the table is closed over, so
    a telemetry frame pays no bytecode wrapper and no second call (together they cost
    as much as the loop)."""

    # heap-locked in tests/mp/frames_cases.py and tests/mp/telemetry_cases.py
    @micropython.viper
    def encode(body, n: int, out) -> int:
        if n > _MAX_BODY:
            raise ValueError("frame body too long")
        pb = ptr8(body)  # noqa: F821
        po = ptr8(out)  # noqa: F821
        t = ptr16(table)  # noqa: F821
        crc = 0xFFFF
        code_at = 0
        code = 1
        w = 1
        i = 0
        while i < n + 2:
            if i < n:
                b = int(pb[i])
                crc = ((crc << 8) ^ int(t[((crc >> 8) ^ b) & 0xFF])) & 0xFFFF
            else:  # the CRC, low byte first, stuffed like the body
                b = crc & 0xFF
                crc = crc >> 8
            if b == 0:
                po[code_at] = code
                code_at = w
                code = 1
            else:
                po[w] = b
                code += 1
            w += 1
            i += 1
        po[code_at] = code
        po[w] = 0
        return w + 1

    return encode
