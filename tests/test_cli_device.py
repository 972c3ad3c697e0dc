"""The clinic's device commands end to end on the emulated board: provision, the guided
protocol (`orthosis record`), then `orthosis deploy` into the board's flash; the next
boot runs the new model."""

from __future__ import annotations

import threading

from core import myo
from hil import study
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from hil.serial_port import SerialPort
from hil.subjects import SubjectStream, subjects
from host import cli
from host import session as sess


def test_provision_record_deploy(tmp_path, make_flash):
    flash = make_flash("button", with_package=False, stream_raw=True)
    port = SerialPort(pty=True)
    plant = Plant(PlantParams(), seed=11)
    screen = study.Screen()
    src = study.SubjectSource(SubjectStream(subjects()["C"], mode=myo.EMG_RAW, seed=3),
                              screen, plant, 20.0)
    rig = Rig(flash, plant, src, serial=port, max_speed=6.0)  # type: ignore[arg-type]
    runner = threading.Thread(target=lambda: rig.run(60.0), daemon=True)
    runner.start()
    key = tmp_path / "clinic.key"
    assert cli.main(["provision", "--port", port.path, "--key-file", str(key)]) == 0
    assert key.stat().st_mode & 0o077 == 0  # the secret is the owner's only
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
    res = Rig(flash, Plant(PlantParams(), seed=12), None).run(2.0)
    assert any("MODEL loaded" in ln for ln in res.console), res.console[:5]
