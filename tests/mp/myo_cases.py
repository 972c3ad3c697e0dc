from fakeboard import LCG

from core import myo
from core.ringbuf import SLOT, PayloadRing


def test_raw_roundtrip_signed():
    a = [-128, -1, 0, 1, 127, -64, 64, 5]
    b = [3, -3, 100, -100, 0, 0, 1, -1]
    p = myo.encode_raw(a, b)
    s1 = [0] * 8
    s2 = [0] * 8
    assert myo.decode_raw(p, len(p), s1, s2) == myo.OK
    assert s1 == a and s2 == b


def test_filtered_roundtrip_uint16():
    v = [0, 1, 255, 256, 1000, 65535, 4242, 7]
    p = myo.encode_filtered(v, status=3)
    out = [0] * 8
    assert len(p) == 17
    assert myo.decode_filtered(p, len(p), out) == myo.OK
    assert out == v


def test_bad_lengths_report_not_raise():
    out = [9] * 8
    assert myo.decode_filtered(bytes(16), 16, out) == myo.TRUNCATED
    assert myo.decode_filtered(bytes(18), 18, out) == myo.OVERSIZE
    assert myo.decode_raw(bytes(3), 3, out, out) == myo.TRUNCATED
    assert myo.decode_raw(bytes(0), 0, out, out) == myo.TRUNCATED
    assert myo.decode_raw(bytes(17), 17, out, out) == myo.OVERSIZE
    assert out == [9] * 8  # nothing written on a bad payload


def test_ring_fifo_and_overflow_drops_the_newest():
    """Full: the IRQ drops what comes (it must not move the tail a get may be copying)."""
    r = PayloadRing(4)
    out = bytearray(SLOT)
    for i in range(6):
        r.put(i % 4, bytes([i] * 16), 1000 + i)
    assert r.dropped == 2
    assert len(r) == 4
    assert r.get(out) == 16 and (r.char, r.t) == (0, 1000) and out[0] == 0
    for i in (1, 2, 3):
        assert r.get(out) == 16
        assert out[15] == i and r.t == 1000 + i
    assert r.get(out) == -1
    r.put(1, bytes([9] * 16), 2000)  # room again: taken
    assert r.get(out) == 16 and r.t == 2000


def test_ring_copies_what_the_irq_hands_it():
    """The stack's buffer is valid only during the IRQ (MicroPython's bluetooth docs): the
    ring must copy the payload, not keep the view; the stack reuses the buffer next."""
    stack = bytearray(range(16))
    r = PayloadRing(2)
    r.put(2, memoryview(stack)[:16], 7)
    for i in range(16):  # the next notification lands in the same buffer
        stack[i] = 0xEE
    out = bytearray(SLOT)
    assert r.get(out) == 16 and r.char == 2
    assert bytes(out[:16]) == bytes(range(16))


def test_ring_keeps_true_length_of_oversize():
    r = PayloadRing(2)
    out = bytearray(SLOT)
    r.put(0, bytes(40), 5)
    assert r.get(out) == 40
    r.put(0, bytes(300), 6)
    assert r.get(out) == 255


def test_random_payloads_never_raise():
    rng = LCG(7)
    out1 = [0] * 8
    out2 = [0] * 8
    for _ in range(500):
        n = rng.next(30)
        p = bytes(rng.next(256) for _ in range(n))
        assert myo.decode_raw(p, n, out1, out2) in (myo.OK, myo.TRUNCATED, myo.OVERSIZE)
        assert myo.decode_filtered(p, n, out1) in (myo.OK, myo.TRUNCATED, myo.OVERSIZE)
