"""The rig's serial tap decodes whole frames with bytes operations: it must see exactly
the frames, and drop exactly the frames, that the firmware's own decoder (core.frames,
fed one byte at a time as the device's link does) sees and drops, however the stream is
cut into syncs."""

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from hil.rig import Tap, unframe
from host.firmware import use_firmware

use_firmware()
from core import frames, link, telemetry  # noqa: E402


def _wire(body: bytes) -> bytes:
    out = bytearray(frames.MAX_WIRE + 1)
    return bytes(out[:frames.encode(body, len(body), out)])


def _reference(stream: bytes) -> tuple[list[bytes], int]:
    d = frames.Decoder()
    got = []
    for b in stream:
        n = d.feed(b)
        if n >= 0:
            got.append(bytes(d.body[:n]))
    return got, d.bad


def _tapped(stream: bytes, cuts: list[int]) -> tuple[list[tuple[int, bytes]], int]:
    tap = Tap()
    start = 0
    for c in sorted(cuts) + [len(stream)]:
        tap.feed(stream[start:c], 0)
        start = max(start, c)
    return [(typ, p) for _, typ, p in tap.messages], tap.bad


bodies = st.binary(min_size=0, max_size=frames.MAX_BODY)
damage = st.one_of(
    st.none(),
    st.tuples(st.just("flip"), st.integers(0, 300), st.integers(1, 255)),
    st.tuples(st.just("cut"), st.integers(0, 300)),
    st.tuples(st.just("junk"), st.binary(min_size=1, max_size=400)),
)


def _damaged(body: bytes, how) -> bytes:
    w = bytearray(_wire(body))
    if how is None:
        return bytes(w)
    if how[0] == "flip":
        i = how[1] % len(w)
        w[i] ^= how[2]
        return bytes(w)
    if how[0] == "cut":
        return bytes(w[:how[1] % len(w)]) + b"\x00"
    return how[1]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(bodies, damage), max_size=12), st.lists(st.integers(0, 4000)))
def test_tap_agrees_with_the_firmware_decoder(frames_, cuts):
    # non-telemetry types, so the tap's messages carry every body back
    stream = b"".join(_damaged(bytes((link.VERSION, link.LOG_LINE)) + b, how)
                      for b, how in frames_)
    want, bad = _reference(stream)
    got, tap_bad = _tapped(stream, cuts)
    assert got == [(w[1], w[2:]) for w in want if len(w) >= 2] and tap_bad == bad


def test_unframe_limits():
    assert unframe(_wire(b"\x01\x02ok")[:-1]) == b"\x01\x02ok"  # without its delimiter
    assert unframe(bytes([7] * 300)) is None  # longer than the decoder holds
    assert unframe(_wire(b"\x01\x02ok")[:-2]) is None  # CRC cut short
    assert unframe(b"\x01\x01\x01") is None  # an empty body: only zeros


def test_telemetry_records_are_timestamped_and_unpacked():
    rec = struct.pack(telemetry.FORMAT, 1000, 7, 500, 1000, 1, 0, 0, 2000, 300, -40, 0, 0,
                      *range(8))
    w = _wire(bytes((link.VERSION, link.TELEMETRY)) + rec)
    tap = Tap()
    tap.feed(w[:10], 5000, t0=100)
    assert not tap.telemetry
    tap.feed(w[10:], 5000, t0=100)
    (row,) = tap.telemetry
    assert row[0] == 1100 and row[1:12] == (7, 500, 1000, 1, 0, 0, 2000, 300, -40, 0, 0)
    assert row[-1] == 5000
