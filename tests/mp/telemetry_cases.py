"""Telemetry on both interpreters: the record's fields and units, each way of packing the
features and of encoding the frame giving the same bytes, and one EMG frame's telemetry
(pack, Link.send, the USB TX ring) with the heap locked under MicroPython."""
from array import array

import micropython
from fakeboard import LCG, FakeBle, FakeBt
from frames_cases import _encoders, _native

from core import frames, link, telemetry
from drivers.ble_link import BleLink
from drivers.usbtx import TxRing


def _feature_paths():
    """Every way this interpreter packs the features: bytecode, and viper where there is
    one."""
    if _native("core.telemetry_viper"):
        assert telemetry._put_features is telemetry._features_fast is not None
        return (telemetry._features, telemetry._features_fast)
    assert telemetry._put_features is telemetry._features
    return (telemetry._features,)


def test_telemetry_pack_scales_without_allocating():
    tel = telemetry.Telemetry(200.535, 21894.0)
    f = array("l", [1, 2, 3, 70000, -5, 6, 7, 8])
    keep = telemetry._put_features
    try:
        for path in _feature_paths():
            telemetry._put_features = path
            micropython.heap_lock()
            try:
                rec = tel.pack(123, 4, 500, 1000, 1, 0, 0x11, 4011, 1642050, -300, 70000, 2,
                               f)
            finally:
                micropython.heap_unlock()
            got = telemetry.unpack(rec)
            assert got[:7] == (123, 4, 500, 1000, 1, 0, 0x11)
            assert got[7] == 2000 and got[8] == 750 and got[9] == -300  # 20.00 mm, 75.0 N
            assert got[10] == 70000 & 0xFFFF and got[11] == 2
            assert got[12:] == (1, 2, 3, 65535, 0, 6, 7, 8)
            got = telemetry.unpack(tel.pack(0, 0, 0, 0, 0, 0, 0, -4011, -2190, 0, 0, 0, f))
            assert got[7] == -2000 and got[8] == -1  # truncated towards zero, like int()
            got = telemetry.unpack(tel.pack(0, 0, 0, 0, 0, 0, 0, 10 ** 6, -10 ** 8, 0, 0, 0,
                                            f))
            assert got[7] == 32767 and got[8] == -32768  # the i16 fields saturate
    finally:
        telemetry._put_features = keep


def test_the_feature_paths_write_the_same_bytes():
    rng = LCG(5)
    paths = _feature_paths()
    edges = (-(1 << 30), -65536, -1, 0, 1, 255, 256, 65535, 65536, (1 << 30) - 1)
    for k in range(300):
        f = array("l", [edges[rng.next(len(edges))] if rng.next(3) == 0 else
                        rng.next(70000) - 2000 for _ in range(8)])
        bufs = [bytearray(telemetry.SIZE + 4) for _ in paths]
        for path, buf in zip(paths, bufs):
            path(buf, 26 + k % 3, f)
        want = bytearray(telemetry.SIZE + 4)
        for i in range(8):
            v = 0 if f[i] < 0 else (65535 if f[i] > 65535 else f[i])
            want[26 + k % 3 + 2 * i] = v & 0xFF
            want[27 + k % 3 + 2 * i] = v >> 8
        for buf in bufs:
            assert buf == want, (k, list(f))


def test_telemetry_frame_into_the_usb_ring_with_heap_locked():
    """What one EMG frame's telemetry costs end to end (tests/mp/bench_pipeline.py times
    it): pack, Link.send (header, CRC-16, COBS) and the TX ring, each way of packing and
    of encoding, the same wire bytes from all of them."""
    tel = telemetry.Telemetry(200.535, 21894.0)
    f = array("l", [812, 1040, 96, 70000, 5120, 0, -3, 2600])
    keep_f, keep_e = telemetry._put_features, frames.encode
    encoders = _encoders()
    wires = []
    try:
        for path in _feature_paths():
            for encode in encoders:
                telemetry._put_features, frames.encode = path, encode
                ring = TxRing(4096)
                ln = link.Link("usb", ring.put, None, None, True)
                ln.send(link.TELEMETRY, tel.buf)  # the first makes the type's wire view
                ring.drop(ring.used())
                micropython.heap_lock()
                try:
                    for i in range(40):  # 40 frames of 48 bytes: the ring does not wrap
                        wire = ln.send(link.TELEMETRY, tel.pack(
                            20000 * i, i, 512, 1030, 1, 0, 0x10, 2006 + i, 438000, 512 - i,
                            3, 0, f))
                finally:
                    micropython.heap_unlock()
                assert ring.used() == 40 * len(wire) and ring.dropped == 0
                wires.append(bytes(wire))
    finally:
        telemetry._put_features, frames.encode = keep_f, keep_e
    assert len(wires) == len(_feature_paths()) * len(encoders)
    assert all(w == wires[0] for w in wires)
    d = frames.Decoder()
    n = -1
    for b in wires[0]:
        n = d.feed(b)
    assert n == 2 + telemetry.SIZE and d.body[:2] == bytes((link.VERSION, link.TELEMETRY))
    rec = telemetry.unpack(bytes(d.body[2:n]))
    assert rec[1] == 39 and rec[12:] == (812, 1040, 96, 65535, 5120, 0, 0, 2600)


def _frames_locked(ln, ring, tel, f, count, drain):
    micropython.heap_lock()
    try:
        for i in range(count):
            wire = ln.send(link.TELEMETRY, tel.pack(
                20000 * i, i, 512, 1030, 1, 0, 0x10, 2006 + i, 438000, 512 - i, 3, 0, f))
            if drain:
                ring.drop(ring.used())
    finally:
        micropython.heap_unlock()
    return wire


def test_telemetry_wrapping_the_usb_ring_allocates_nothing():
    """Hours of frames wrap the ring every size / 48 frames: the wrap copies without a
    view (a view of the message and two slices of it were 48 B each time), and the bytes
    come out as they went in."""
    tel = telemetry.Telemetry(200.535, 21894.0)
    f = array("l", [812, 1040, 96, 70000, 5120, 0, -3, 2600])
    ring = TxRing(1000)  # 1000 / 48: a wrap every 21 frames, at every offset in turn
    ln = link.Link("usb", ring.put, None, None, True)
    ln.send(link.TELEMETRY, tel.buf)
    ring.drop(ring.used())
    wire = _frames_locked(ln, ring, tel, f, 500, True)
    assert ring.dropped == 0
    while ring._w % ring.size + len(wire) <= ring.size:  # up to a frame that wraps
        ln.send(link.TELEMETRY, tel.buf)
        ring.drop(ring.used())
    wire = _frames_locked(ln, ring, tel, f, 1, False)
    out = bytearray(len(wire))
    assert ring.take(out, len(out)) == len(wire) and bytes(out) == bytes(wire)


def test_telemetry_to_a_bonded_ble_host_allocates_nothing():
    """The same frame to a bonded host over BLE, in ATT-sized notifies: a view per chunk
    was 16 B each, three a frame, at 50 Hz."""
    tel = telemetry.Telemetry(200.535, 21894.0)
    f = array("l", [812, 1040, 96, 70000, 5120, 0, -3, 2600])
    stack = FakeBle()
    server = BleLink(FakeBt(), stack, "orthosis", None)
    server.conn, server.secure = 0, True
    ring = TxRing(4096)
    ln = link.Link("usb", ring.put, None, None, True)
    server.write(ln.send(link.TELEMETRY, tel.buf))  # the first frame makes the views
    stack.n = 0
    micropython.heap_lock()
    try:
        for i in range(20):
            wire = ln.send(link.TELEMETRY, tel.pack(
                20000 * i, i, 512, 1030, 1, 0, 0x10, 2006 + i, 438000, 512 - i, 3, 0, f))
            ring.drop(ring.used())
            assert server.write(wire) == len(wire)
    finally:
        micropython.heap_unlock()
    assert stack.n == 20 * len(wire)
    assert bytes(stack.sent[stack.n - len(wire):stack.n]) == bytes(wire)


def test_the_ble_host_link_sends_what_a_reused_bytearray_holds_now():
    """A view is kept for the next frame, a copy is not (REVIEW helper-24: the slices of a
    bytearray written twice at one length sent its old bytes the second time)."""
    stack = FakeBle()
    server = BleLink(FakeBt(), stack, "orthosis", None)
    server.conn, server.secure = 0, True
    frame = bytearray(b"A" * 50)
    server.write(frame)
    frame[:] = b"B" * 50
    server.write(frame)
    assert bytes(stack.sent[50:100]) == b"B" * 50
