"""Fuzzing the decoders that face the outside world: the host-link frame decoder and
message handler, and the Myo payload decoders. Whatever arrives, nothing raises, bad
input is counted, and the state stays usable."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from core import auth, frames, link, myo
from core.ringbuf import SLOT, PayloadRing

FUZZ = settings(max_examples=400, deadline=None)


@FUZZ
@given(st.binary(max_size=2000))
def test_frame_decoder_survives_anything(data: bytes) -> None:
    dec = frames.Decoder()
    for b in data:
        n = dec.feed(b)
        assert -1 <= n <= frames.MAX_BODY
    # and still decodes a good frame afterwards
    out = bytearray(frames.MAX_WIRE + 1)
    w = frames.encode(b"\x01\x01", 2, out)
    got = [dec.feed(b) for b in b"\x00" + bytes(out[:w])]
    assert got[-1] == 2


@FUZZ
@given(st.binary(min_size=1, max_size=frames.MAX_BODY))
def test_frame_corruption_is_detected(body: bytes) -> None:
    out = bytearray(frames.MAX_WIRE + 1)
    w = frames.encode(body, len(body), out)
    wire = bytearray(out[:w])
    wire[len(wire) // 2] ^= 0x5A  # one corrupted byte in the middle
    dec = frames.Decoder()
    results = [dec.feed(b) for b in wire]
    assert max(results) < 0  # CRC-16 catches every single-byte error
    assert dec.bad >= 1


class _Sink:
    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self.handled = 0

    def write(self, data) -> None:
        self.sent.append(bytes(data))

    def handler(self, ln, typ, body, start, end) -> None:
        self.handled += 1
        if typ in link.AUTHED:
            raise AssertionError("an unauthenticated message reached the handler")


@FUZZ
@given(st.lists(st.binary(max_size=80), max_size=20))
def test_link_rejects_forged_messages(bodies: list[bytes]) -> None:
    """Random bodies, well framed: authenticated types never get through without the
    key, everything else is answered or refused, nothing raises."""
    sink = _Sink()
    state = link.Auth("/nonexistent-root")
    state.hmac = auth.Hmac(b"k" * 32)
    ln = link.Link("usb", sink.write, state, sink.handler, usb=True)
    out = bytearray(frames.MAX_WIRE + 1)
    for body in bodies:
        w = frames.encode(body, len(body), out)
        ln.feed(out, w)
    assert state.last == 0  # no counter was ever accepted


@FUZZ
@given(st.binary(max_size=40), st.integers(min_value=0, max_value=3))
def test_myo_payload_decoders_and_ring_survive_anything(payload: bytes, char: int) -> None:
    ring = PayloadRing(4)
    slot = bytearray(SLOT)
    a, b = [0] * 8, [0] * 8
    for _ in range(6):
        ring.put(char, payload, 0)
    assert ring.dropped == 2
    n = ring.get(slot)
    assert n == min(len(payload), 255)
    st_raw = myo.decode_raw(slot, n, a, b)
    st_fil = myo.decode_filtered(slot, n, a)
    assert st_raw == (myo.OK if n == 16 else (myo.TRUNCATED if n < 16 else myo.OVERSIZE))
    assert st_fil == (myo.OK if n == 17 else (myo.TRUNCATED if n < 17 else myo.OVERSIZE))
    assert all(-128 <= v <= 65535 for v in a + b)
