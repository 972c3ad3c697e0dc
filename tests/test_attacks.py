"""Each security hole of issue 11, tried against the emulated device (the firmware in the
device's MicroPython, on the emulated board) or the CLI: refused, and with the security
log entry it leaves. `make attacks` runs these one by one and prints the table
(tests/attack_table.py); a reviewer can run any one with pytest -k.

Some holes are tried where they live, in other test files (the table names them): the
REPL hand-over (test_link_hil), a stranger bonded over BLE (test_link_hil), a secret that
cannot be written (tests/mp/safety_cases), hostile files at the CLI (test_cli_inputs),
the fuzzer with the MAC check removed (test_fuzz).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from core import link
from hil import maintenance
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from hil.serial_port import SerialPort
from host import cli
from host import flash as hflash
from host import package as hpackage
from host import session as se
from host.devlink import DeviceLink, Refused, SerialTransport

OBSERVED = Path(__file__).resolve().parent.parent / "build" / "attacks"


def observed(attack: str, text: str) -> None:
    """What the attack met, for the table `make attacks` prints."""
    OBSERVED.mkdir(parents=True, exist_ok=True)
    (OBSERVED / f"{attack}.txt").write_text(text.strip() + "\n")


def _boot(flash: Path, split, seconds: float = 3.0) -> RunResult:
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=3), Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    return rig.run(seconds)


def _security(flash: Path) -> str:
    p = flash / "security.log"
    return p.read_text() if p.exists() else ""


def _line(log: str, word: str) -> str:
    hits = [ln for ln in log.splitlines() if word in ln]
    assert hits, f"no security log line with {word!r}:\n{log}"
    return hits[-1]


def _live(flash: Path, split, host: Callable[[DeviceLink, Rig], None], key: bytes,
          seconds: float = 60.0) -> RunResult:
    """Boot `flash` normally and run host(dev, rig) on its USB port until it returns."""
    rec = split.test
    port = SerialPort(pty=True)
    rig = Rig(flash, Plant(PlantParams(), seed=4), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=10.0)
    out: list[RunResult] = []
    runner = threading.Thread(target=lambda: out.append(rig.run(seconds)), daemon=True)
    runner.start()
    try:
        assert port.path is not None
        with DeviceLink(SerialTransport(port.path), key=key, timeout=10.0) as dev:
            dev.wait_ready()
            host(dev, rig)
    finally:
        rig.stop()
        runner.join(timeout=120)
    return out[0]


def _wait(pred: Callable[[], bool], timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


# --- packages ---------------------------------------------------------------------------

def test_a_package_changed_without_the_key_does_not_run(make_flash, split) -> None:
    """The issue's attack: open_index flipped in manifest.json inverts the command."""
    flash = make_flash("emg")
    mf = flash / "package" / "manifest.json"
    m = json.loads(mf.read_text())
    m["open_index"] = 1 - m["open_index"]
    mf.write_text(json.dumps(m))
    res = _boot(flash, split)
    assert res.lines("package signature invalid")
    assert res.trace["duty"].max() <= 0  # button only, and nobody pressed it
    line = _line(_security(flash), "signature invalid")
    observed("package-forged", f"refused at boot, button only; security.log: {line}")


def test_source_beside_the_model_never_runs(make_flash, split, tmp_path) -> None:
    """A model.py next to the checked file is what MicroPython would import."""
    flash = make_flash("emg")
    marker = tmp_path / "pwned"
    (flash / "package" / "model.py").write_text(
        f"open({str(marker)!r}, 'w').write('ran')\n"
        "def score(x):\n    return [0.0, 1.0]\n")
    res = _boot(flash, split)
    assert not marker.exists()
    assert res.lines("unlisted file 'model.py'")
    assert res.trace["duty"].max() <= 0
    line = _line(_security(flash), "unlisted file")
    observed("package-unlisted-source", f"not imported, package refused; security.log: {line}")


def test_a_package_naming_a_path_outside_its_folder_is_refused(make_flash, package, tmp_path,
                                                                split) -> None:
    flash = make_flash("emg")
    secret = (flash / "secret.bin").read_bytes()
    evil = tmp_path / "evil" / "package"
    shutil.copytree(package, evil)
    (evil.parent / "secret.bin").write_bytes(b"x" * 32)
    m = json.loads((evil / "manifest.json").read_text())
    m["files"]["../secret.bin"] = {"bytes": 32, "sha256": "00"}
    (evil / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(hflash.FlashError, match="plain .mpy or .bin names") as e:
        hflash.install_package_emulated(flash, evil)
    assert (flash / "secret.bin").read_bytes() == secret
    # the same manifest on the device, even signed with its own key: refused there too
    for name in m["files"]:
        if name != "../secret.bin":
            shutil.copyfile(evil / name, flash / "package" / name)
    raw = (json.dumps(m, indent=1) + "\n").encode()
    (flash / "package" / "manifest.json").write_bytes(raw)
    (flash / "package" / "manifest.sig").write_text(
        hflash.modelpkg.signature(hflash.auth.Hmac(secret), raw))
    res = _boot(flash, split)
    assert res.lines("bad file entry '../secret.bin'")
    assert (flash / "secret.bin").read_bytes() == secret
    observed("package-path-escape", f"host: {e.value}; device: refused at boot; "
             f"security.log: {_line(_security(flash), 'bad file entry')}")


def test_an_older_package_is_refused(make_flash, package, split, tmp_path) -> None:
    flash = make_flash("emg")
    key = hflash.emulated_key(flash)
    new = hpackage.signed_copy(package, key, tmp_path / "new", counter=2000,
                               device_id=hflash.EMU_DEVICE_ID)
    old = hpackage.signed_copy(package, key, tmp_path / "old", counter=1000,
                               device_id=hflash.EMU_DEVICE_ID)
    hflash.install_package_emulated(flash, new)
    assert _boot(flash, split, 2.0).lines("MODEL loaded")  # the device has run 2000
    assert (flash / "package.counter").read_text() == "2000"
    with pytest.raises(hflash.FlashError, match="rollback refused"):
        hflash.install_package_emulated(flash, old)
    hflash.plant_package(flash, old, sign=False)  # written to the flash by other means
    res = _boot(flash, split, 2.0)
    assert res.lines("rollback refused: package 1000 is older than 2000")
    observed("package-rollback", "host install refused; planted: refused at boot; "
             f"security.log: {_line(_security(flash), 'rollback refused')}")


def test_evaluate_never_runs_code_it_did_not_build(tmp_path, package, split, capsys) -> None:
    """`orthosis evaluate` on someone else's package: its model.py is not executed."""
    theirs = tmp_path / "theirs"
    shutil.copytree(package, theirs)
    marker = tmp_path / "pwned"
    src = (theirs / "model.py").read_text()
    (theirs / "model.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n" + src)
    m = json.loads((theirs / "manifest.json").read_text())
    m["backend"] = "m2cgen"
    (theirs / "manifest.json").write_text(json.dumps(m))
    session = se.write_session(tmp_path / "t.session.csv",
                               se.from_recording(split.test, {"subject": "12345"}))
    rc = cli.main(["evaluate", str(theirs), str(session)])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_REFUSED, err
    assert not marker.exists()
    assert "not built on this computer" in err
    observed("evaluate-foreign-code", f"exit {rc}, model.py not executed: {err.strip()}")


# --- the host link ----------------------------------------------------------------------

def _provisioned(make_flash, **cfg) -> tuple[Path, bytes]:
    flash = make_flash("host", with_package=False, host_lease_ms=60000, **cfg)
    key = os.urandom(32)
    maintenance.provision(flash, key)
    return flash, key


def test_a_replay_after_provisioning_the_same_key_again_is_refused(make_flash, split) -> None:
    flash, key = _provisioned(make_flash)
    seen: dict = {}

    def host(dev: DeviceLink, rig: Rig) -> None:
        dev.set_mode("host")
        recorded = dev.signed(link.TENDON, struct.pack("<H", 900))
        dev.request(recorded, (link.ACK,))
        assert _wait(lambda: dev.telemetry and dev.telemetry[-1][7] > 1700)  # 18 mm (0.01 mm)
        dev.authed(link.TENDON, struct.pack("<H", 100))
        assert _wait(lambda: dev.telemetry and dev.telemetry[-1][7] < 300)  # 2 mm
        dev.authed(link.PROVISION, key)  # the same key again, as `orthosis provision` does
        dev.hello()
        with pytest.raises(Refused) as e:
            dev.request(recorded, (link.ACK,))
        seen["reason"] = e.value.reason
        n = len(dev.telemetry)
        assert _wait(lambda: len(dev.telemetry) > n + 50)
        seen["x"] = max(r[7] for r in dev.telemetry[n:])

    _live(flash, split, host, key)
    assert seen["reason"] == link.R_UNAUTH and seen["x"] < 300
    line = _line(_security(flash), "message 04 refused: bad MAC")
    observed("replay-after-reprovision", f"NAK bad MAC, tendon stayed at "
             f"{seen['x'] / 100:.1f} mm; security.log: {line}")


def test_a_counter_at_its_last_value_does_not_lock_the_host_out(make_flash, split) -> None:
    flash, key = _provisioned(make_flash)
    seen: dict = {}

    def host(dev: DeviceLink, rig: Rig) -> None:
        assert dev.info is not None
        top = link.body(link.KEEPALIVE, link.sign(dev._hmac, dev.info.nonce, link.KEEPALIVE,
                                                  0xFFFFFFFF, b""))
        dev.request(top, (link.ACK,))
        with pytest.raises(Refused) as e:
            dev.authed(link.KEEPALIVE)  # every counter is spent now ...
        seen["spent"] = e.value.reason
        old = dev.info.nonce
        info = dev.hello()  # ... until the next HELLO: a new nonce, counters from 0
        dev.counter = 0
        seen["renewed"] = info.nonce != old and info.last_counter == 0
        dev.set_mode("host")

    _live(flash, split, host, key)
    assert seen["spent"] == link.R_REPLAY and seen["renewed"]
    observed("counter-exhaustion", "next HELLO renewed the nonce, the host carried on; "
             f"security.log: {_line(_security(flash), 'nonce renewed')}")


def test_a_flood_of_forgeries_is_logged_bounded_and_provisioning_still_saves(
        make_flash, split) -> None:
    flash, key = _provisioned(make_flash)
    new_key = os.urandom(32)
    forger = hflash.auth.Hmac(os.urandom(32))

    def host(dev: DeviceLink, rig: Rig) -> None:
        assert dev.info is not None
        for i in range(3000):  # as fast as the port takes them
            body = link.body(link.TENDON, link.sign(forger, dev.info.nonce, link.TENDON,
                                                    i + 1, b"\x84\x03"))
            dev.send_raw(body)
        time.sleep(2.0)
        for _ in range(200):  # strangers connecting over the radio, again and again
            rig.host_radio.connect()
            rig.host_radio.connected.wait(5)
            rig.host_radio.disconnect()
            rig.host_radio.disconnected.wait(5)
        dev.hello()
        dev.authed(link.PROVISION, new_key)

    res = _live(flash, split, host, key, seconds=120.0)
    assert (flash / "secret.bin").read_bytes() == new_key
    sec = _security(flash)
    bad = _line(sec, "refused: bad MAC")
    assert "more)" in bad  # repeats counted, not one line each
    sizes = {p.name: p.stat().st_size for p in flash.iterdir() if p.suffix == ".log"}
    assert sum(sizes.values()) <= 2 * (65536 + 16384), sizes
    assert sec.count("refused: bad MAC") < 100
    # every forgery reached the device and was counted: USB is flow-controlled (the host's
    # writes wait for the device's FIFO), so none is lost on the way, and none uncounted
    held = re.findall(r"refused: bad MAC.*?(?:\(\+(\d+) more\))?$", sec, re.M)
    seen = sum(1 + int(more or 0) for more in held)
    assert seen == 3000, seen
    assert res.returncode == 0
    observed("auth-flood", f"3000 forgeries and 200 radio connections: "
             f"{sec.count('bad MAC')} security.log lines, logs {sum(sizes.values())} B "
             f"(bound {2 * (65536 + 16384)} B), PROVISION saved; e.g. {bad}")
