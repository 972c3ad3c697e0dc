"""Host-link framing in viper: the table-driven CRC-16 and the COBS encoder of core.frames.

Native code, like core.forest_viper (mpy-cross -march for the board); core.frames falls
back to its bytecode functions when this module is missing. Same wire bytes as
core.frames.crc16 and core.frames.encode (see there). Only MicroPython runs this.
"""
import micropython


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


# heap-locked in tests/mp/frames_cases.py
@micropython.viper
def cobs(body, n: int, crc: int, out) -> int:
    """COBS of body[:n] + crc16_le into out, then the 0x00 delimiter; returns the length."""
    pb = ptr8(body)  # noqa: F821
    po = ptr8(out)  # noqa: F821
    code_at = 0
    code = 1
    w = 1
    i = 0
    while i < n + 2:
        if i < n:
            b = int(pb[i])
        elif i == n:
            b = crc & 0xFF
        else:
            b = crc >> 8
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
