"""Host-link framing on both interpreters: round trips, corruption, resync, and a
decoder that allocates nothing while it eats garbage (heap locked under MicroPython)."""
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
