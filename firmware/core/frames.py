"""Host-link framing: COBS-delimited frames with a CRC-16, decoded without raising.

Wire: COBS(body + crc16_le(body)) followed by one 0x00. COBS keeps 0x00 out of the
frame, so a receiver that lost bytes resynchronises at the next delimiter. The CRC is
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), table-driven (512 bytes, one lookup per
byte instead of eight shifts: the bitwise loop cost more than the classifier). The same
module runs on the device and on the host, so both ends frame bytes identically; the
device runs core.frames_viper where its image has it, CPython `binascii.crc_hqx` (the
same CRC, in C).
"""
import binascii
import sys
from array import array

from micropython import const

MAX_BODY = const(250)  # one COBS block: a frame never needs more than one overhead code
MAX_WIRE = const(254)

OK = const(0)
BAD_CRC = const(1)
BAD_COBS = const(2)
OVERSIZE = const(3)
EMPTY = const(4)


def _table():
    t = array("H", bytes(512))
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
        t[i] = c
    return t


TABLE = _table()

def _fast():
    """(viper crc16, viper encode) on MicroPython where the image has them, else Nones."""
    if sys.implementation.name != "micropython":
        return None, None
    try:
        from core.frames_viper import crc16, encoder
    except Exception:  # not in this image, or native code for another architecture
        return None, None
    return crc16, encoder(TABLE)


_crc_fast, _encode_fast = _fast()
_crc_hqx = getattr(binascii, "crc_hqx", None)  # CPython's; MicroPython has none


# heap-locked in tests/mp/frames_cases.py
def crc16(buf, n, crc=0xFFFF):
    if _crc_fast is not None:
        return _crc_fast(buf, n, crc, TABLE)
    if _crc_hqx is not None:
        return _crc_hqx(memoryview(buf)[:n], crc)
    t = TABLE
    for i in range(n):
        crc = ((crc << 8) ^ t[((crc >> 8) ^ buf[i]) & 0xFF]) & 0xFFFF
    return crc


# heap-locked in tests/mp/frames_cases.py
def _encode(body, n, out):
    if n > MAX_BODY:
        raise ValueError("frame body too long")
    crc = crc16(body, n)
    code_at = 0
    code = 1
    w = 1
    for i in range(n + 2):
        if i < n:
            b = body[i]
        elif i == n:
            b = crc & 0xFF
        else:
            b = crc >> 8
        if b == 0:
            out[code_at] = code
            code_at = w
            code = 1
            w += 1
        else:
            out[w] = b
            w += 1
            code += 1
    out[code_at] = code
    out[w] = 0
    return w + 1


# encode(body, n, out): frame body[:n] into out; returns the wire length including the
# delimiter. The viper encoder where there is one, so a frame is a single native call.
encode = _encode if _encode_fast is None else _encode_fast


class Decoder:
    """Feed wire bytes; complete frames come back one at a time, corrupt ones counted."""

    def __init__(self):
        self._raw = bytearray(MAX_WIRE + 1)
        self.body = bytearray(MAX_WIRE)
        self._n = 0
        self._overflow = False
        self.bad = 0  # frames dropped: CRC, COBS or size
        self.frames = 0

    def feed(self, byte):
        """One wire byte. Returns the body length of a good frame just completed, or -1."""
        if byte != 0:
            if self._n < len(self._raw):
                self._raw[self._n] = byte
                self._n += 1
            else:
                self._overflow = True
            return -1
        n = self._n
        self._n = 0
        if self._overflow:
            self._overflow = False
            self.bad += 1
            return -1
        if n == 0:
            return -1  # idle delimiters between frames
        m = self._unstuff(n)
        if m < 0:
            self.bad += 1
            return -1
        self.frames += 1
        return m

    def _unstuff(self, n):
        """Body length of a good frame, or minus the reason it is not one."""
        raw = self._raw
        body = self.body
        r = 0
        w = 0
        while r < n:
            code = raw[r]
            end = r + code
            if code == 0 or end > n:
                return -BAD_COBS
            r += 1
            while r < end:
                body[w] = raw[r]
                w += 1
                r += 1
            if r < n and code < 0xFF:
                body[w] = 0
                w += 1
        if w < 3:
            return -EMPTY
        m = w - 2
        if m > MAX_BODY:
            return -OVERSIZE
        if crc16(body, m) != body[m] | (body[m + 1] << 8):
            return -BAD_CRC
        return m
