"""The host's link client (host/devlink.py) against the firmware's own App on the fake
board, in this process: every request, its reply and its refusals, without the emulator
(issue 14: the link client under coverage). And the event-log line parser."""

from __future__ import annotations

import struct
import sys
import threading
import time
from pathlib import Path

import pytest

from host import devlink, eventlog

sys.path.insert(0, str(Path(__file__).resolve().parent / "mp"))
from fakeboard import FakeBoard, cfg, fresh  # noqa: E402

from core import faults, link, telemetry  # noqa: E402
from core.app import App  # noqa: E402

KEY = bytes(range(32))


class Loopback:
    """The USB port between DeviceLink and an App stepped by a thread of its own."""

    def __init__(self, board: FakeBoard, app: App):
        self.board, self.app = board, app
        self.lock = threading.Lock()
        self.taken = 0
        self.stop = threading.Event()
        self.broken: Exception | None = None
        self.thread = threading.Thread(target=self._device, daemon=True)
        self.thread.start()

    def _device(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                b = self.board
                b.sleep_until(b.t + self.app.period)
                self.app.step(b.ticks_us())
                self.app.log.flush(2)
                self.app.steps += 1
            time.sleep(0.0005)

    def write(self, data: bytes) -> None:
        with self.lock:
            self.board.rx += bytes(data)

    def read(self) -> bytes:
        if self.broken is not None:
            raise self.broken
        with self.lock:
            chunks = self.board.tx[self.taken:]
            self.taken += len(chunks)
        if not chunks:
            time.sleep(0.002)
        return b"".join(chunks)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)


@pytest.fixture
def device(tmp_path, monkeypatch):
    monkeypatch.setenv("ORTHO_TMP", str(tmp_path))
    b = FakeBoard(fresh("devlink"))
    app = App(b, cfg(mode="button"))
    app.auth.provision(KEY)
    app.start()
    loop = Loopback(b, app)
    dev = devlink.DeviceLink(loop, key=KEY, timeout=5.0)
    yield dev, app, loop
    dev.close()


def test_hello_then_authenticated_requests_change_the_device(device):
    dev, app, loop = device
    info = dev.hello()
    assert info.provisioned and info.mode == 1 and info.device_id == FakeBoard.DEVICE_ID
    assert info.nonce == app.auth.nonce and info.model == "" and dev.counter == 0
    assert not dev.wait_ready(timeout=10.0).faults & faults.SAFE_MASK  # homed and tared
    dev.set_mode("host")
    assert app.mode == 2 and dev.mode() == "host"
    dev.tendon(0.5)
    assert app.host_share == 500
    dev.tendon(7.0)  # clamped to the stroke before it is sent
    assert app.host_share == 1000
    later = (app.board.ticks_us() + 60_000_000) & 0x3FFFFFFF  # a minute ahead
    dev.tendon(0.25, at_tick=later)
    assert (app.host_at, app.host_next, app.host_share) == (later, 250, 1000)
    dev.keepalive()
    assert dev.config_get("stroke_mm") == app.cfg["stroke_mm"]
    dev.config_set(l_open=650)
    assert app.cfg["l_open"] == 650
    with pytest.raises(ValueError, match="l_open: must be within 0..1000"):
        dev.config_set(l_open=5000)  # checked on the host: nothing sent
    assert dev.model_info() == dict.fromkeys(link.MODEL_INFO_KEYS)
    assert dev.counter == app.auth.last == 6
    assert "BOOT" in dev.fetch_log() and "PROVISION" not in dev.fetch_log()
    assert isinstance(dev.fetch_log(security=True), str)
    with dev.lease(every_s=0.05):
        time.sleep(0.3)
    assert dev.error is None and app.auth.last > 6  # the lease's keepalives went through
    assert dev.corrupt_frames == 0


def test_refusals_come_back_as_refused_with_the_reason(device):
    dev, app, loop = device
    dev.hello()
    with pytest.raises(devlink.Refused, match="refused in this state") as e:
        dev.set_mode("emg")  # no model on this device
    assert (e.value.typ, e.value.reason) == (link.MODE, link.R_DENIED)
    body = dev.signed(link.KEEPALIVE)
    dev.request(body, (link.ACK,))
    with pytest.raises(devlink.Refused, match="replayed"):
        dev.request(body, (link.ACK,))  # the same counter again
    stranger = devlink.DeviceLink(Loopback.__new__(Loopback), key=None)
    stranger._stop.set()
    with pytest.raises(devlink.LinkError, match="cannot authenticate"):
        stranger.signed(link.TENDON)
    assert app.auth.replayed == 1


def test_a_port_that_goes_away_or_a_silent_device_is_unreachable(device):
    dev, app, loop = device
    dev.hello()
    loop.stop.set()
    loop.thread.join(timeout=2)
    dev.timeout = 0.3
    with pytest.raises(devlink.Unreachable, match="did not answer in 0.3 s"):
        dev.hello()
    loop.broken = OSError("unplugged")
    time.sleep(0.1)
    with pytest.raises(devlink.Unreachable, match="went away"):
        dev.hello()


def test_telemetry_and_log_lines_are_dispatched_not_queued(device):
    dev, app, loop = device
    seen = []
    dev.on_telemetry = seen.append
    raw = []
    dev.on_raw = lambda t, p: raw.append((t, p))
    dev._dispatch(link.LOG_LINE, b"1:0.000 I X y")
    dev._dispatch(link.RAW_EMG, struct.pack("<I", 9) + bytes(16))
    dev._dispatch(link.RAW_EMG, bytes(5))  # not a raw record: dropped
    assert dev.logs[-1] == "1:0.000 I X y" and raw == [(9, bytes(16))]
    rec = struct.pack(telemetry.FORMAT, *range(1, 21))
    dev._dispatch(link.TELEMETRY, rec)
    assert seen == [telemetry.unpack(rec)] == dev.telemetry
    dev._dispatch(link.ACK, b"\x05\x00")  # a reply: queued for the request waiting on it
    assert dev._replies.get_nowait() == (link.ACK, b"\x05\x00")


def test_wait_ready_returns_once_no_safety_fault_is_active(device):
    dev, app, loop = device
    info = dev.wait_ready(timeout=5.0)
    assert not info.faults & faults.SAFE_MASK
    app.safety.latch(faults.ENCODER)
    t0 = time.monotonic()
    info = dev.wait_ready(timeout=0.2)  # never ready: gives up with the faults it saw
    assert info.faults & faults.ENCODER and time.monotonic() - t0 < 3


def test_provision_sets_a_first_and_then_a_new_key(tmp_path, monkeypatch):
    monkeypatch.setenv("ORTHO_TMP", str(tmp_path))
    b = FakeBoard(fresh("devprov"))
    b.pressed = True  # maintenance: the first key needs physical presence
    app = App(b, cfg(mode="button"))
    app.start()
    b.pressed = False
    loop = Loopback(b, app)
    with devlink.DeviceLink(loop, timeout=5.0) as dev:
        dev.provision(KEY)
        assert dev.info is not None and dev.info.provisioned
        new = bytes(32)
        dev.provision(new)  # signed with the old key
        assert app.auth.hmac.mac(b"x") == devlink.auth.Hmac(new).mac(b"x")


def test_info_and_key_files_are_checked(tmp_path):
    with pytest.raises(devlink.LinkError, match="INFO too short"):
        devlink.parse_info(bytes(24))
    info = devlink.parse_info(struct.pack("<B8s8sBBHI", 1, b"A" * 8, b"N" * 8, 1, 3, 9, 77)
                              + b"model-x")
    assert info == devlink.Info(1, b"A" * 8, b"N" * 8, True, 3, 9, 77, "model-x")
    p = tmp_path / "key"
    p.write_bytes(bytes(31))
    with pytest.raises(devlink.LinkError, match="a device secret is 32 bytes, found 31"):
        devlink.load_key(p)
    p.write_bytes(KEY)
    assert devlink.load_key(p) == KEY
    with pytest.raises(devlink.Unreachable, match="cannot open /nonexistent/tty"):
        devlink.SerialTransport("/nonexistent/tty")


def test_event_log_lines_parse_to_records():
    r = eventlog.parse("3:12.345 E FAULT LOADCELL_SILENT after 60 ms")
    assert r == eventlog.Record(3, 12.345, "E", "FAULT", "LOADCELL_SILENT after 60 ms")
    assert r.word == "LOADCELL_SILENT"
    r = eventlog.parse("1:0 I BOOT")
    assert r == eventlog.Record(1, 0.0, "I", "BOOT", "") and r.word == ""
    for junk in ("", "hello", "a b", "x:1.0 I C t", "1:y I C t", "1:1.z I C t", "11.0 I C t",
                 "1:1. I C t"):
        assert eventlog.parse(junk) is None, junk
    assert eventlog.records(["1:1.000 I A b", "noise", "2:0.5 W B"]) == [
        eventlog.Record(1, 1.0, "I", "A", "b"), eventlog.Record(2, 0.5, "W", "B", "")]
