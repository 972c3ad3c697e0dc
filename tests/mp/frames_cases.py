"""Host-link framing on both interpreters: round trips, corruption, resync, and a
decoder that allocates nothing while it eats garbage (heap locked under MicroPython)."""
import sys

import micropython
from fakeboard import LCG, raises

from core import frames


def _wire(body):
    out = bytearray(frames.MAX_WIRE + 1)
    n = frames.encode(body, len(body), out)
    return bytes(out[:n])


def _decode_all(dec, data):
    got = []
    for b in data:
        n = dec.feed(b)
        if n >= 0:
            got.append(bytes(dec.body[:n]))
    return got


def test_roundtrip_and_no_zero_inside_frames():
    rng = LCG(9)
    dec = frames.Decoder()
    for _ in range(200):
        n = 1 + rng.next(frames.MAX_BODY)
        body = bytes(rng.next(4) and rng.next(256) for _ in range(n))
        w = _wire(body)
        assert 0 not in w[:-1] and w[-1] == 0
        assert _decode_all(dec, w) == [body]
    assert dec.bad == 0
    raises(ValueError, frames.encode, bytes(251), 251, bytearray(300))


def test_bit_flips_are_counted_and_the_next_frame_survives():
    dec = frames.Decoder()
    good = _wire(b"\x01\x02hello")
    flips = 0
    for i in range(len(good) - 1):
        bad = bytearray(good)
        bad[i] ^= 0x10
        if bad[i] == 0:
            continue
        flips += 1
        assert _decode_all(dec, bytes(bad) + good) == [b"\x01\x02hello"]
    assert flips > 5 and dec.bad >= flips


def test_oversize_and_truncated_frames_are_dropped():
    dec = frames.Decoder()
    assert _decode_all(dec, bytes([7] * 600) + b"\x00" + _wire(b"ok!")) == [b"ok!"]
    assert dec.bad == 1
    w = _wire(b"truncated body")
    assert _decode_all(dec, w[:5] + b"\x00" + _wire(b"ok!")) == [b"ok!"]
    assert dec.bad == 2


def test_garbage_never_allocates():
    dec = frames.Decoder()
    rng = LCG(4)
    buf = bytearray(4096)
    for i in range(len(buf)):
        buf[i] = rng.next(256) if rng.next(8) else 0
    micropython.heap_lock()
    try:
        for i in range(len(buf)):
            dec.feed(buf[i])
    finally:
        micropython.heap_unlock()
    assert dec.bad > 0


def _crc_bitwise(buf, n):
    crc = 0xFFFF
    for i in range(n):
        crc ^= buf[i] << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _cobs_reference(body):
    """COBS by the book, for any length up to one block."""
    out = bytearray()
    block = bytearray()
    for b in bytes(body) + b"\x00":
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block = bytearray()
        else:
            block.append(b)
    return bytes(out) + b"\x00"


def test_crc_is_ccitt_false_whatever_computes_it():
    assert frames.crc16(b"123456789", 9) == 0x29B1  # the catalogue's check value
    rng = LCG(8)
    for n in (0, 1, 2, 17, 64, 250):
        buf = bytearray(rng.next(256) for _ in range(n))
        assert frames.crc16(buf, n) == _crc_bitwise(buf, n), n
        if frames._crc_fast is not None:  # the viper table walk against the bytecode one
            assert frames._crc_fast(buf, n, 0xFFFF, frames.TABLE) == _crc_bitwise(buf, n)


def test_encode_is_cobs_of_body_and_crc():
    rng = LCG(9)
    for n in (0, 1, 5, 40, 120, 250):
        body = bytearray(rng.next(256) if rng.next(3) else 0 for _ in range(n))
        crc = _crc_bitwise(body, n)
        want = _cobs_reference(body + bytes([crc & 0xFF, crc >> 8]))
        assert _wire(body) == want, n


def _native(module):
    """True where core.frames and core.telemetry must pick a viper module up: MicroPython,
    and the module in the image (a failed pick-up would only show as a slower frame)."""
    if sys.implementation.name != "micropython":
        return False
    try:
        __import__(module)
    except ImportError:
        return False  # an image without native code (tests/test_core_cases.py runs one)
    return True


def _encoders():
    """Every encode this interpreter has: the bytecode one, and the viper one."""
    if _native("core.frames_viper"):
        assert frames._encode_fast is not None and frames.encode is frames._encode_fast
        return (frames._encode, frames._encode_fast)
    assert frames.encode is frames._encode
    return (frames._encode,)


def test_encode_allocates_nothing():
    body = bytearray(range(1, 45))  # a telemetry-sized record
    body[3] = body[20] = 0
    out = bytearray(frames.MAX_WIRE + 1)
    for encode in _encoders():
        want = encode(body, len(body), out)
        micropython.heap_lock()
        try:
            for _ in range(20):
                n = encode(body, len(body), out)
        finally:
            micropython.heap_unlock()
        assert n == want


def test_the_viper_encoder_frames_every_body_as_the_bytecode_one():
    # one fused pass (CRC while stuffing) against crc16 then COBS: every length, zeros
    # anywhere (runs, first, last), and a body that is a prefix of a longer buffer, as
    # core.link.Link.send hands its message buffer over
    rng = LCG(21)
    encoders = _encoders()
    outs = [bytearray(frames.MAX_WIRE + 1) for _ in encoders]
    bodies = [bytes(frames.MAX_BODY), bytes([0xFF]) * frames.MAX_BODY, b"\x00\x01\x00"]
    for n in range(frames.MAX_BODY + 1):
        bodies.append(bytes(rng.next(256) if rng.next(3) else 0 for _ in range(n)))
    for body in bodies:
        for n in {len(body), len(body) // 2}:
            buf = bytearray(body) + b"\x5a" * 7  # bytes past n must not reach the wire
            want = _cobs_reference(body[:n] + bytes(_le(_crc_bitwise(body, n))))
            for encode, out in zip(encoders, outs):
                w = encode(buf, n, out)
                assert bytes(out[:w]) == want, (encode, n)
    for encode in encoders:
        raises(ValueError, encode, bytes(251), 251, bytearray(300))


def _le(crc):
    return (crc & 0xFF, crc >> 8)


def test_feed_returns_exactly_minus_one_unless_a_frame_is_complete():
    # feed's contract: the body length of a good frame just completed, else -1 (callers
    # test `>= 0`, the host `>= 2`; -1 is the one value promised)
    dec = frames.Decoder()
    good = _wire(b"\x05")
    assert [dec.feed(b) for b in good] == [-1] * (len(good) - 1) + [1]  # inside: -1
    assert dec.feed(0) == -1  # an idle delimiter
    bad = bytearray(good)
    bad[1] ^= 0x01  # the body byte: the CRC no longer matches
    assert [dec.feed(b) for b in bad][-1] == -1 and dec.bad == 1
    for _ in range(len(dec._raw) + 1):  # one byte more than the buffer: overflow
        assert dec.feed(7) == -1
    assert dec.feed(0) == -1 and dec.bad == 2
    assert _decode_all(dec, good) == [b"\x05"]


def test_a_one_byte_body_is_the_shortest_frame():
    # body + 2 CRC bytes: 3 unstuffed bytes is the least a frame holds, 2 is a bare CRC
    dec = frames.Decoder()
    for body in (b"\x05", b"\x00"):
        assert _decode_all(dec, _wire(body)) == [body], body
    assert dec.frames == 2 and dec.bad == 0
    assert _decode_all(dec, _wire(b"")) == [] and dec.bad == 1  # CRC of nothing: EMPTY


def test_drop_reasons_are_distinct_and_positive():
    # _unstuff returns minus the reason: each must be > 0 (so the result is < 0, never a
    # body length) and no two the same (a reason names one cause)
    reasons = (frames.BAD_CRC, frames.BAD_COBS, frames.OVERSIZE, frames.EMPTY)
    assert min(reasons) > 0
    assert len(set(reasons + (frames.OK,))) == 5 and frames.OK not in reasons
