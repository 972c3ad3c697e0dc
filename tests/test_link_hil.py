"""Host link end to end: the host's pyserial code on the emulated board's pty, against
the flashed firmware in the MicroPython unix port."""

from __future__ import annotations

import os
import struct
import threading
import time

import numpy as np
import pytest

from core import faults, frames, link, telemetry
from drivers import ble_link
from drivers.bleutil import le_bytes
from hil import maintenance
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from hil.serial_port import BACKLOG_MAX, SerialPort
from host import devlink
from host.devlink import DeviceLink, Refused, SerialTransport

RUN_S = 300.0  # a 5 min emulated session


def _wait(pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def session(make_flash, split):
    """The firmware running 5 emulated minutes of replayed EMG, a host on its pty, after
    the clinic provisioned it in maintenance mode (`secret` is the key it was given)."""
    flash = make_flash("button", with_package=False, host_lease_ms=60000)
    key = os.urandom(32)
    seen: dict = {}

    def clinic(port: str, rig: Rig) -> None:
        with DeviceLink(SerialTransport(port), timeout=10.0) as dev:
            seen["before"] = dev.hello()
            with pytest.raises(devlink.LinkError):
                dev.set_mode("host")  # no key on the host side yet
            dev.provision(key)
            seen["after"] = dev.info
            with pytest.raises(Refused) as e:  # maintenance: nothing moves until restart
                dev.set_mode("host")
            seen["maintenance"] = e.value.reason

    maintenance.session(flash, clinic)
    rec = split.test
    emg = np.tile(rec.emg, (int(RUN_S // rec.duration_s) + 1, 1))
    port = SerialPort(pty=True)
    # the host runs on wall time, the rig at most 10x faster: a lease of a minute of device
    # time is a few seconds of the host's, and a host reading the pty keeps up with the
    # telemetry on a busy machine too (a device that outruns its host drops frames, by
    # design: the test is of the link, not of how fast the emulator can go)
    rig = Rig(flash, Plant(PlantParams(), seed=8), Replay(emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=10.0)
    out: list = []
    runner = threading.Thread(target=lambda: out.append(rig.run(RUN_S)), daemon=True)
    runner.start()
    dev = DeviceLink(SerialTransport(port.path), key=key, timeout=10.0)
    dev.seen = seen  # type: ignore[attr-defined]
    yield rig, dev, out, runner
    dev.close()
    runner.join(timeout=120)


def test_host_link_end_to_end(session):
    rig, dev, out, runner = session
    before, after = dev.seen["before"], dev.seen["after"]
    assert before.version == link.VERSION and not before.provisioned
    assert before.device_id == bytes.fromhex(rig.device_id)
    assert after.provisioned and after.nonce != before.nonce  # a new secret, a new nonce
    assert dev.seen["maintenance"] == link.R_DENIED
    info = dev.hello()
    assert info.provisioned and info.nonce != after.nonce  # a new boot, a new nonce

    # a forger without the secret
    forger = devlink.auth.Hmac(os.urandom(32))
    forged = link.body(link.MODE, link.sign(forger, dev.info.nonce, link.MODE, 10_000, b"\x02"))
    with pytest.raises(Refused) as e:
        dev.request(forged, (link.ACK,))
    assert e.value.reason == link.R_UNAUTH

    # the real host moves the tendon, once the device is ready
    assert not dev.wait_ready().faults & faults.SAFE_MASK
    dev.set_mode("host")
    with dev.lease(every_s=0.1):  # a host target stands only while the host renews it
        move = dev.signed(link.TENDON, b"\xf4\x01")  # 500 permille
        dev.request(move, (link.ACK,))
        assert _wait(lambda: dev.telemetry and abs(dev.telemetry[-1][7] - 1000) < 40), \
            dev.telemetry[-1] if dev.telemetry else None
        # a recorded copy of that very message, replayed later, is refused
        with pytest.raises(Refused) as e:
            dev.request(move, (link.ACK,))
        assert e.value.reason == link.R_REPLAY
        # a replay of a bigger move does not move it either: still at 10 mm
        seen = len(dev.telemetry)
        assert _wait(lambda: len(dev.telemetry) > seen + 100)
        assert abs(dev.telemetry[-1][7] - 1000) < 40
        assert dev.telemetry[-1][10] >= 2  # rejects counted and reported in telemetry
    # the lease lapses with the host's silence: the device lets the hand go by itself
    assert _wait(lambda: dev.telemetry[-1][7] < 50, 20)

    # configuration and the event log
    assert dev.config_get("stroke_mm") == 20.0
    dev.config_set(l_open=650)
    assert dev.config_get("l_open") == 650
    log = dev.fetch_log()
    assert "PROVISION" in log and "BOOT" in log

    runner.join(timeout=120)
    assert out, "rig did not finish"
    res = out[0]
    assert res.returncode == 0
    # telemetry at the EMG rate with no gaps, as the host received it
    # all of it but what was still in the USB FIFO when the rig powered off: a host that
    # lags (a loaded machine) leaves more there, never more than the FIFO holds
    fifo_frames = BACKLOG_MAX // struct.calcsize(telemetry.FORMAT)
    assert _wait(lambda: len(dev.telemetry) >= len(res.telemetry) - fifo_frames, 10), (
        len(dev.telemetry), len(res.telemetry))
    frames = np.array([r[1] for r in dev.telemetry])
    gaps = [(int(frames[i]), int(d)) for i, d in enumerate(np.diff(frames)) if d != 1]
    assert not gaps, f"gaps in the telemetry the host received (after frame, size): {gaps}"
    t = np.array([r[0] for r in res.telemetry], dtype=float)
    streamed_s = (t[-1] - t[0]) / 1e6
    assert streamed_s > RUN_S - 2.0
    assert abs(len(frames) / streamed_s - 50.0) < 0.5
    assert dev.corrupt_frames == 0


def test_ble_link_needs_bonding_and_authentication(make_flash, split, tmp_path):
    """The same protocol over the device's GATT server, through bleak's BleakClient on
    an emulated radio backend: an unbonded link is ignored, a bonded one works, and a
    provisioned secret is still needed to move the motor."""
    from hil.bleak_backend import backend_for
    from host.devlink import BleTransport

    rec = split.test
    flash = make_flash("button", with_package=False, host_lease_ms=30000)
    key = os.urandom(32)
    maintenance.provision(flash, key)  # over USB, the button held at power-on
    usb_port = SerialPort(pty=True)
    rig = Rig(flash, Plant(PlantParams(), seed=9), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=usb_port, max_speed=10.0)
    out: list = []
    runner = threading.Thread(target=lambda: out.append(rig.run(40.0)), daemon=True)
    runner.start()
    usb = DeviceLink(SerialTransport(usb_port.path), key=key, timeout=10.0)
    usb.wait_ready()

    # an unbonded BLE link: the device does not listen
    radio = rig.host_radio
    heard: list[bytes] = []
    radio.on_notify = lambda handle, data: heard.append(data)
    radio.connect()
    assert radio.connected.wait(10)
    radio.pair(bond=False)
    wire = bytearray(frames.MAX_WIRE + 1)
    hello = link.body(link.HELLO)
    n = frames.encode(hello, len(hello), wire)
    time.sleep(0.3)
    radio.write(le_bytes(ble_link.RX_UUID), bytes(wire[:n]))
    time.sleep(0.5)
    assert not heard  # no INFO, no telemetry over an unbonded link
    radio.disconnect()
    assert radio.disconnected.wait(10)
    time.sleep(0.3)

    ble = DeviceLink(BleTransport("orthosis", backend=backend_for(radio)), key=key,
                     timeout=10.0)
    info = ble.hello(prove=False)  # bonded, the key not proved yet: who it is, no more
    assert info.provisioned and info.device_id == usb.info.device_id
    assert info.mode == link.MODE_WITHHELD and not info.faults and not info.model
    with pytest.raises(Refused) as e:  # no provisioning over the air, even when bonded:
        ble.request(link.body(link.PROVISION, os.urandom(32)), (link.ACK,))
    assert e.value.reason == link.R_DENIED  # refused before any MAC is looked at (R11-5)
    # bonded but not yet proved the key: no health data, no configuration, no log
    for body in (link.body(link.CONFIG_GET, b"stroke_mm"), link.body(link.LOG_FETCH, bytes(4)),
                 link.body(link.MODEL_INFO)):
        with pytest.raises(Refused) as e:
            ble.request(body, (link.CONFIG, link.LOG_CHUNK, link.MODEL))
        assert e.value.reason == link.R_UNAUTH
    time.sleep(0.5)
    assert not ble.telemetry
    ble.set_mode("host")  # an authenticated message: this link has proved the key
    with ble.lease(every_s=0.05):
        ble.tendon(0.25)
        assert _wait(lambda: ble.telemetry and abs(ble.telemetry[-1][7] - 500) < 40)
    assert ble.config_get("stroke_mm") == 20.0
    ble.close()
    usb.close()
    runner.join(timeout=120)
    res = out[0]
    assert any("not bonded: ignored" in ln for ln in res.console)
    assert any("encrypted and bonded" in ln for ln in res.console)


def test_the_repl_is_handed_over_only_in_maintenance(make_flash, tmp_path):
    """No REPL on a shipping device: `make flash PORT=` asks for it over the link, and
    only a device powered on with its button held (physical presence) hands it over."""
    from host import flash as hflash

    flash = make_flash("button", with_package=False)
    port = SerialPort(pty=True)
    rig = Rig(flash, Plant(PlantParams(), seed=14), serial=port, max_speed=5.0)
    runner = threading.Thread(target=lambda: rig.run(6.0), daemon=True)
    runner.start()
    with pytest.raises(hflash.FlashError, match="not in maintenance"):
        hflash.enter_repl(port.path)
    usb_id = "e0e0e0e0e0e00001"  # enter_repl returns it: the package is signed for it
    rig.stop()
    runner.join(timeout=60)
    said: list[str] = []
    res = maintenance.session(flash, lambda p, r: said.append(
        "ok" if hflash.enter_repl(p) == usb_id else "another id"), seconds=6.0)
    assert said == ["ok"]
    assert any("REPL (maintenance)" in ln for ln in res.console)
    assert res.trace["duty"].max() <= 0 and res.trace["clutch"].max() == 0  # inert
    sec = (flash / "security.log").read_text()
    assert "MAINTENANCE entered" in sec and "REPL handed to the host" in sec
