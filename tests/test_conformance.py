"""The emulator held to tests and clients that others wrote: MicroPython's own
multi-instance Bluetooth tests against the emulated `bluetooth` module (two instances on
the emulated radio), and a third-party Myo client from the package index (pymyo, over
bleak), unmodified, against the emulated armband through the project's bleak backend."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import numpy as np
import pymyo
import pytest
from pymyo.types import (
    ClassifierMode,
    EmgMode,
    ImuMode,
    SleepMode,
    UnlockType,
    VibrationType,
)

from core import features
from hil import conformance
from hil import myo as emu
from hil.bleak_backend import myo_backend_for
from hil.emg_source import Replay
from hil.myo import EmulatedMyo

ADDRESS = "C0:FF:EE:00:00:01"
ROOT = Path(__file__).resolve().parent.parent


def test_micropython_bluetooth_tests_pass_against_the_emulated_module(tmp_path):
    results = conformance.run(out=tmp_path)
    assert {r.test for r in results} == set(conformance.EXPECTED)
    bad = [r for r in results if not r.ok]
    assert not bad, "\n\n".join(f"{r.test}: expected {r.want}, got {r.got}\n{r.detail}"
                                for r in bad)
    required = {"ble_gap_connect", "ble_characteristic", "ble_descriptor",
                "ble_gattc_discover_services", "ble_subscribe", "ble_gatt_data_transfer",
                "ble_mtu", "ble_irq_calls"}  # what issue 15 asks for at least
    assert required <= {r.test for r in results if r.got == "pass"}


def test_conformance_with_a_relative_out_as_the_makefile_passes_it(monkeypatch):
    """`make conformance` gives `--out build/conformance`, relative to the repository,
    while the upstream driver runs in the unpacked MicroPython tree: the instance script
    must still be found (every test read "missing" when it was passed on as given)."""
    out = Path("build") / "conformance-relative-out"
    monkeypatch.chdir(ROOT)
    try:
        results = conformance.run(["ble_gap_connect"], out)
        assert [r.got for r in results] == ["pass"], (ROOT / out / "run-multitests.log")
    finally:
        shutil.rmtree(ROOT / out, ignore_errors=True)


class _Session:
    """What pymyo handed its callbacks, in arrival order."""

    def __init__(self) -> None:
        self.emg: list[tuple[int, ...]] = []
        self.fv: list[tuple[int, ...]] = []
        self.imu: list[tuple] = []
        self.taps: list[tuple[int, int]] = []
        self.locks: list[bool] = []
        self.poses: list[int] = []


async def _pymyo_session(armband: EmulatedMyo, emg_mode: EmgMode, seconds: float,
                         speed: float) -> tuple[_Session, dict]:
    got = _Session()
    facts: dict = {}
    backend = myo_backend_for(armband, speed=speed)
    async with pymyo.Myo(ADDRESS, backend=backend) as m:  # its connect subscribes to all
        m.on_emg(lambda pair: got.emg.extend(pair))
        m.on_emg_smooth(lambda values: got.fv.append(tuple(values)))
        m.on_imu(lambda q, acc, gyro: got.imu.append((tuple(q), acc, gyro)))
        m.on_tap(lambda direction, count: got.taps.append((direction, count)))
        m.on_lock(lambda locked: got.locks.append(locked))
        m.on_pose(lambda pose: got.poses.append(int(pose)))
        facts["firmware"] = await m.firmware_version
        facts["info"] = await m.info
        facts["battery"] = await m.battery
        await m.set_sleep_mode(SleepMode.NEVER_SLEEP)
        await m.set_led_colors((0, 255, 255), (255, 0, 255))
        await m.vibrate(VibrationType.SHORT)
        await m.vibrate2((100, 128), (200, 255))
        await m.set_mode(emg_mode=emg_mode, imu_mode=ImuMode.ALL,
                         classifier_mode=ClassifierMode.ENABLED)
        await m.unlock(UnlockType.HOLD)
        await m.user_action()
        await asyncio.sleep(0.05)
        with armband.lock:  # the wearer taps the armband, the classifier sees a fist
            armband.tap(armband.clock_us, direction=1, count=2)
            armband.pose(armband.clock_us, 0x0001)
        await asyncio.sleep(seconds)
        await m.set_mode(emg_mode=EmgMode.NONE, imu_mode=ImuMode.NONE,
                         classifier_mode=ClassifierMode.DISABLED)
        try:
            await m.name  # the GAP service is bluetoothd's: BlueZ exports none of it
            facts["name"] = "readable"
        except Exception as e:  # noqa: BLE001  (what pymyo lets through)
            facts["name"] = type(e).__name__
    return got, facts


@pytest.mark.parametrize("mode", ["raw", "fv"])
def test_pymyo_streams_exactly_the_recording(split, mode):
    """pymyo 2.2.3 from the package index, unmodified, on bleak's BleakClient with the
    project's backend over the emulated radio: its connect (discovery, subscribing to
    IMU, motion, classifier, FV and the four EMG characteristics by UUID), its own
    set-up commands (never sleep, LED, vibrate, extended vibrate, set mode with IMU and
    classifier, unlock, user action), then streaming: every EMG sample it hands its
    callback is the recording's, in order, from the first one."""
    rec = split.test
    if mode == "raw":
        source = Replay(rec.emg[:4000], rec.rate_hz, rec.emg_mode)
        emg_mode, want = EmgMode.EMG_RAW, rec.emg[:4000]
    else:  # 50 Hz envelopes (EMG mode 0x01, as the paper's lab recorded)
        frames, _ = features.raw_to_frames(rec.emg[:8000].tolist())
        env = np.clip(np.asarray(frames), 0, 0xFFFF)
        source = Replay(env, 50.0, emu.EMG_FILTERED)
        emg_mode, want = EmgMode.SMOOTH, env
    armband = EmulatedMyo(source, firmware=(1, 5, 1970, 2))
    got, facts = asyncio.run(_pymyo_session(armband, emg_mode, seconds=0.8, speed=10.0))

    samples = np.asarray(got.emg if mode == "raw" else got.fv)
    n = len(samples)
    assert n > (1000 if mode == "raw" else 250), n  # ~8 s of armband time
    assert np.array_equal(samples, want[:n])
    assert (got.fv if mode == "raw" else got.emg) == []  # only the mode asked for
    # its set-up reached the armband as myohw.h commands, and did what they say
    assert armband.commands[0] == bytes((emu.CMD_SLEEP_MODE, 1, 1))
    assert armband.led == (bytes((0, 255, 255)), bytes((255, 0, 255)))
    assert armband.vibrate2_steps == [(100, 128), (200, 255), (0, 0), (0, 0), (0, 0), (0, 0)]
    assert armband.vibrations == 2 and armband.user_actions == 1
    assert armband.commands[-1] == bytes((emu.CMD_SET_MODE, 3, 0, 0, 0))
    assert facts["firmware"] == (1, 5, 1970, 2)
    assert facts["battery"] == 0x55
    assert facts["info"].unlock_pose == pymyo.types.Pose.DOUBLE_TAP
    assert facts["name"] == "BleakCharacteristicNotFoundError"
    # IMU at 50 Hz: unit quaternion, 1 g along z, 10 deg/s about z
    assert len(got.imu) > 300
    q, acc, gyro = got.imu[-1]
    assert abs(sum(c * c for c in q) - 1) < 1e-3
    assert acc == (0.0, 0.0, 1.0) and gyro == (0.0, 0.0, 10.0)
    assert got.taps == [(1, 2)] and got.poses == [0x0001]
    assert got.locks == [False]  # unlock(HOLD) with the classifier on: one unlocked event


class _Instance:
    """One device on the emulated radio, spoken to in hil/mp/radiolink.py's framing (the
    part of an instance's stack the radio sees), so a test decides when it answers."""

    def __init__(self, address: str) -> None:
        import socket

        host, port = address.split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=5)
        hello = self._exactly(7)
        self.addr_type, self.addr = hello[0], hello[1:]
        self.sock.settimeout(None)

    def _exactly(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            assert chunk, "the radio closed the link"
            buf += chunk
        return buf

    def send(self, op: int, payload: bytes) -> None:
        import struct

        self.sock.sendall(struct.pack("<BH", op, len(payload)) + payload)

    def event(self, timeout_s: float) -> tuple[int, bytes] | None:
        """The next IRQ event (code, payload), or None if none comes within timeout_s."""
        import struct

        self.sock.settimeout(timeout_s)
        try:
            head = self._exactly(7)
        except TimeoutError:
            return None
        finally:
            self.sock.settimeout(None)
        _, code, n = struct.unpack("<IBH", head)
        return code, self._exactly(n)

    def wait(self, code: int, timeout_s: float = 5.0) -> bytes:
        import time

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.event(deadline - time.monotonic())
            if got is not None and got[0] == code:
                return got[1]
        raise AssertionError(f"no IRQ event {code} in {timeout_s} s")


def _connected(air, flags: int) -> tuple[_Instance, _Instance, int, int]:
    """A server with one characteristic (value handle 12, past the stack's own services)
    and a client connected to it: both, and each side's conn handle."""
    import struct

    from hil import radio as r
    from hil.gatt import uuid16

    server, client = _Instance(air.address), _Instance(air.address)
    for d in (server, client):
        d.send(r.OP_ACTIVE, b"\x01")
    layout = (struct.pack("<BHHB", 0, 10, 0, 2) + uuid16(0xAAAA)
              + struct.pack("<BHHB", 1, 12, flags, 2) + uuid16(0xBBBB))
    server.send(r.OP_GATTS_REGISTER, layout)
    server.send(r.OP_ADVERTISE, struct.pack("<iBB", 20_000, 1, 0))
    client.send(r.OP_CONNECT, struct.pack("<BIII", server.addr_type, 2000, 0, 0)
                + server.addr)
    conn = struct.unpack_from("<H", client.wait(r.PERIPHERAL_CONNECT))[0]
    server_conn = struct.unpack_from("<H", server.wait(r.CENTRAL_CONNECT))[0]
    return server, client, conn, server_conn


def test_a_write_completes_only_after_the_server_has_taken_it():
    """On a stack the write response leaves the server only once its access callback
    (MicroPython's GATTS_WRITE IRQ) has run, and reaches the client at a later connection
    event. A radio that answered the client at the instant it notified the server let
    ble_descriptor's next write land on a peripheral that had not polled the first (one
    of its events lost: the upstream test flaked under load). Here the server's stack
    holds on to the write: the client hears nothing until it lets go."""
    import struct

    from hil import radio as r
    from hil.gatt import WRITE

    with r.Radio() as air:
        server, client, conn, server_conn = _connected(air, WRITE)
        for k in range(3):
            client.send(r.OP_WRITE, struct.pack("<HHB", conn, 12, 1) + b"v%d" % k)
            write = server.wait(r.GATTS_WRITE)
            assert write == struct.pack("<HH", server_conn, 12) + b"v%d" % k
            # the server's handler has not returned: ten connection intervals of silence
            assert client.event(10 * r.INTERVAL_S) is None
            server.send(r.OP_WRITE_TAKEN, write[:4])
            done = client.wait(r.WRITE_DONE)
            assert done == struct.pack("<HHH", conn, 12, 0)


def _burst(payload: bytes) -> list[tuple[int, bytes]]:
    import struct

    out, i = [], 0
    while i < len(payload):
        code, n = struct.unpack_from("<BH", payload, i)
        out.append((code, payload[i + 3:i + 3 + n]))
        i += 3 + n
    return out


def test_a_reads_result_and_its_end_reach_the_client_as_one_message():
    """NimBLE raises READ_RESULT and READ_DONE from one callback (ble_gattc_attr_read_cb),
    back to back in its task. The radio once sent them as two messages on two timers, and
    the client's main program ran between them: ble_characteristic printed `gattc_write`
    before `_IRQ_GATTC_READ_DONE 0` (4 runs in 15). A value the server's stack answers
    (its IRQ handler asked first), the radio's own CCCD value, and a refused read (the
    end alone) are each one message."""
    import struct

    from hil import radio as r
    from hil.gatt import NOTIFY, READ

    with r.Radio() as air:
        server, client, conn, server_conn = _connected(air, READ | NOTIFY)
        client.send(r.OP_READ, struct.pack("<HH", conn, 12))
        assert server.wait(r.GATTS_READ_REQUEST) == struct.pack("<HH", server_conn, 12)
        server.send(r.OP_READ_REPLY, struct.pack("<HHB", server_conn, 12, 0) + b"periph0")
        got = client.event(2.0)
        assert got is not None and got[0] == r.BURST, got
        assert _burst(got[1]) == [(r.READ_RESULT, struct.pack("<HH", conn, 12) + b"periph0"),
                                  (r.READ_DONE, struct.pack("<HHH", conn, 12, 0))]
        client.send(r.OP_READ, struct.pack("<HH", conn, 13))  # the CCCD: the radio keeps it
        got = client.event(2.0)
        assert got is not None and got[0] == r.BURST, got
        assert _burst(got[1]) == [(r.READ_RESULT, struct.pack("<HH", conn, 13) + b"\0\0"),
                                  (r.READ_DONE, struct.pack("<HHH", conn, 13, 0))]
        client.send(r.OP_READ, struct.pack("<HH", conn, 12))  # the handler refuses it
        server.wait(r.GATTS_READ_REQUEST)
        server.send(r.OP_READ_REPLY, struct.pack("<HHB", server_conn, 12, 0x0E))
        assert client.event(2.0) == (r.READ_DONE, struct.pack("<HHH", conn, 12, 0x0E))
        assert client.event(5 * r.INTERVAL_S) is None  # and nothing after it


def test_the_device_dispatches_a_burst_as_the_events_it_holds(tmp_path):
    """hil/mp/radiolink.py in the device's interpreter, against a radio played here: a
    BURST reaches the IRQ handler as its events, in order, with their payloads."""
    import socket
    import struct
    import subprocess

    from hil import radio as r

    listen = socket.socket()
    listen.bind(("127.0.0.1", 0))
    listen.listen(1)
    host, port = listen.getsockname()
    code = ("import bluetooth, time\n"
            "ble = bluetooth.BLE()\n"
            "got = []\n"
            "def irq(event, data):\n"
            "    got.append((event, tuple(bytes(x) if isinstance(x, memoryview) else x "
            "for x in data)))\n"
            "ble.irq(irq)\n"
            "ble.active(1)\n"
            "t0 = time.ticks_ms()\n"
            "while len(got) < 3 and time.ticks_diff(time.ticks_ms(), t0) < 5000:\n"
            "    time.sleep_ms(10)\n"
            "print(got)\n")
    script = conformance.instance_script(tmp_path)
    proc = subprocess.Popen([str(script), "-c", code], env={"ORTHO_RADIO": f"{host}:{port}"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        listen.settimeout(10)
        s, _ = listen.accept()
        s.sendall(bytes((0,)) + bytes(6))  # its address
        s.settimeout(10)
        f = s.makefile("rb")
        while True:  # its requests, up to active(1): its IRQ handler is in place
            op, n = struct.unpack("<BH", f.read(3))
            f.read(n)
            if op == r.OP_ACTIVE:
                break

        def event(code: int, p: bytes) -> bytes:
            return struct.pack("<IBH", 0, code, len(p)) + p

        burst = b"".join(struct.pack("<BH", c, len(p)) + p for c, p in (
            (r.READ_RESULT, struct.pack("<HH", 1, 12) + b"periph0"),
            (r.READ_DONE, struct.pack("<HHH", 1, 12, 0))))
        s.sendall(event(r.BURST, burst) + event(r.WRITE_DONE, struct.pack("<HHH", 1, 12, 0)))
        out, _ = proc.communicate(timeout=20)
        s.close()
    finally:
        proc.kill()
        listen.close()
    assert out.strip().splitlines()[-1] == (
        "[(15, (1, 12, b'periph0')), (16, (1, 12, 0)), (17, (1, 12, 0))]"), out


def test_only_tests_lost_to_a_crashed_instance_run_a_second_time(tmp_path, monkeypatch):
    """The driver stops at an instance that died: the tests it never reported run once
    more, alone; a test whose output differed is a failure at once, and one lost twice
    stays missing."""
    calls: list[list[str]] = []
    first = {"ble_characteristic": "fail", "ble_descriptor": "pass"}  # then a crash

    def drive(todo, script, tree, out):
        calls.append(list(todo))
        if len(calls) == 1:
            return dict(first), {"ble_characteristic": ["-x", "+y"]}, "BrokenPipeError"
        return {"ble_irq_calls": "pass"}, {}, "exited 0"

    monkeypatch.setattr(conformance, "_drive", drive)
    names = ["ble_characteristic", "ble_descriptor", "ble_irq_calls", "ble_mtu"]
    res = {r.test: r for r in conformance.run(names, out=tmp_path)}
    assert calls == [names, ["ble_irq_calls", "ble_mtu"]]
    assert res["ble_characteristic"].got == "fail" and not res["ble_characteristic"].rerun
    assert res["ble_irq_calls"].ok and res["ble_irq_calls"].rerun
    assert res["ble_mtu"].got == "missing" and not res["ble_mtu"].ok
    assert "second time" in conformance.table([res["ble_irq_calls"]])
