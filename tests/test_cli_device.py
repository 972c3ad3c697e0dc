"""The clinic's device commands end to end on the emulated board: provision, the guided
protocol (`orthosis record`), then `orthosis deploy` into the board's flash; the next
boot runs the new model."""

from __future__ import annotations

import json
import threading

from core import myo
from hil import maintenance, study
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from hil.serial_port import SerialPort
from hil.subjects import SubjectStream, subjects
from host import cli
from host import session as sess
from host.flash import emulated_key


def _provision(flash, key) -> None:
    """`orthosis provision` against the board powered on with its button held."""
    codes: list[int] = []
    maintenance.session(flash, lambda port, rig: codes.append(
        cli.main(["provision", "--port", port, "--key-file", str(key)])))
    assert codes == [0]


def test_provision_record_deploy(tmp_path, make_flash):
    flash = make_flash("button", with_package=False, stream_raw=True)
    key = tmp_path / "clinic.key"
    _provision(flash, key)
    assert key.stat().st_mode & 0o077 == 0  # the secret is the owner's only
    port = SerialPort(pty=True)
    plant = Plant(PlantParams(), seed=11)
    screen = study.Screen()
    src = study.SubjectSource(SubjectStream(subjects()["C"], mode=myo.EMG_RAW, seed=3),
                              screen, plant, 20.0)
    rig = Rig(flash, plant, src, serial=port, max_speed=6.0)  # type: ignore[arg-type]
    runner = threading.Thread(target=lambda: rig.run(60.0), daemon=True)
    runner.start()
    out = tmp_path / "s.session.csv"
    rc = cli.main(["-q", "record", "--port", port.path, "--key-file", str(key), "--out",
                   str(out), "--scale", "0.6", "--subject", "C"])
    assert rc == 0
    s = sess.read_session(out)
    assert s.has_device and s.meta["subject"] == "C"
    assert abs(s.rec.duration_s - 0.6 * 45.0) < 0.5
    # without the key nothing that moves the tendon can be done
    other = tmp_path / "other.key"
    other.write_bytes(bytes(32))
    assert cli.main(["-q", "record", "--port", port.path, "--key-file", str(other), "--out",
                     str(tmp_path / "x.session.csv")]) == 4
    runner.join(timeout=120)
    assert cli.main(["deploy", str(out), "--out", str(tmp_path / "model"), "--flash",
                     str(flash)]) == 0
    # the help promises EMG control: the next boot starts in it
    assert json.loads((flash / "config.json").read_text())["mode"] == "emg"
    res = Rig(flash, Plant(PlantParams(), seed=12), None).run(2.0)
    assert any("MODEL loaded" in ln for ln in res.console), res.console[:5]


def test_cues_only_record_on_an_emg_device_never_actuates_and_restores_its_mode(
        tmp_path, make_flash, split):
    """`orthosis record --cues-only` on a device set up for EMG control with a model: the
    device is put in monitor mode for the recording (it classifies, never retracts, while
    the subject opens on cue), says so in the session, and is back in EMG mode after."""
    from hil.emg_source import Replay
    from host.devlink import DeviceLink, SerialTransport

    flash = make_flash("emg", stream_raw=True)
    key = tmp_path / "clinic.key"
    key.write_bytes(emulated_key(flash))  # the key its package was signed with
    key.chmod(0o600)
    _provision(flash, key)  # provisioned again, with the key the clinic holds
    port = SerialPort(pty=True)
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=13), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=6.0)
    out: list = []
    runner = threading.Thread(target=lambda: out.append(rig.run(25.0)), daemon=True)
    runner.start()
    session = tmp_path / "cues.session.csv"
    assert cli.main(["-q", "record", "--port", port.path, "--key-file", str(key), "--out",
                     str(session), "--cues-only", "--scale", "0.4"]) == 0
    with DeviceLink(SerialTransport(port.path), key=key.read_bytes()) as dev:
        assert dev.mode() == "emg"  # restored
    runner.join(timeout=120)
    res = out[0]
    s = sess.read_session(session)
    assert not s.has_device and "monitor" in s.meta["device"]
    tel = res.telemetry
    recording = tel["mode"] == 3
    assert recording.sum() > 100  # the recording ran in monitor mode ...
    assert (tel["command"][recording] == 1).any()  # ... while EMG said OPEN ...
    t_rec = tel["t_us"][recording]
    tr = res.trace
    during = (tr["t_us"] >= t_rec.min()) & (tr["t_us"] <= t_rec.max())
    assert tr["duty"][during].max() <= 0  # ... and the tendon never retracted
