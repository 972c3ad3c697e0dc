"""The CLI as a new user meets it: every device or user error one line that says what to
do, with the documented exit code, and nothing written; a device that goes away noticed
within a second; status and log; --version; global options after the subcommand."""

from __future__ import annotations

import os
import threading
import time

from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from hil.serial_port import SerialPort
from host import cli

NO_PORT = "/dev/nonexistent-orthosis"


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_a_wrong_port_is_one_line_and_writes_nothing(tmp_path, capsys):
    key = tmp_path / "clinic.key"
    assert cli.main(["provision", "--port", NO_PORT, "--key-file", str(key)]) == cli.EXIT_DEVICE
    line = _one_line(capsys.readouterr().err)
    assert NO_PORT in line and "plugged in" in line
    assert not key.exists()  # no secret made for a device that never took it
    key.write_bytes(bytes(32))
    out = tmp_path / "s.session.csv"
    assert cli.main(["record", "--port", NO_PORT, "--key-file", str(key), "--out",
                     str(out)]) == cli.EXIT_DEVICE
    _one_line(capsys.readouterr().err)
    assert not out.exists()
    session = tmp_path / "x.session.csv"
    session.write_text("not read: the device is reached first\n")
    t = time.monotonic()
    assert cli.main(["deploy", str(session), "--port", NO_PORT, "--key-file", str(key),
                     "--out", str(tmp_path / "model")]) == cli.EXIT_DEVICE
    assert time.monotonic() - t < 3  # before training, not after
    _one_line(capsys.readouterr().err)
    assert not (tmp_path / "model").exists()


def test_deploy_over_ble_says_what_to_do(tmp_path, capsys):
    s = tmp_path / "x.session.csv"
    s.write_text("")
    assert cli.main(["deploy", str(s), "--ble", "C0:FF:EE:00:00:02", "--out",
                     str(tmp_path / "m")]) == cli.EXIT_REFUSED
    assert "--port" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "m").exists()


def test_record_myo_without_an_adapter_fails_before_any_cue(tmp_path, capsys):
    out = tmp_path / "m.session.csv"
    t = time.monotonic()
    rc = cli.main(["record", "--myo", "C0:FF:EE:00:00:09", "--out", str(out)])
    assert rc == cli.EXIT_DEVICE and time.monotonic() - t < 30
    line = _one_line(capsys.readouterr().err)
    assert "Bluetooth" in line
    assert not out.exists()


def test_version_and_global_options_after_the_subcommand(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("orthosis ")
    ap = cli.parser()
    assert ap.parse_args(["import", "x", "-q"]).quiet
    assert ap.parse_args(["-q", "import", "x"]).quiet
    assert not ap.parse_args(["import", "x"]).quiet
    assert ap.parse_args(["record", "--out", "x", "-q"]).quiet


def _provisioned(flash, tmp_path):
    """The clinic's key file and the device's secret, as `orthosis provision` in
    maintenance mode leaves them (tests/test_cli_device.py runs that)."""
    from host.cli_device import save_key

    secret = os.urandom(32)
    (flash / "secret.bin").write_bytes(secret)
    key = tmp_path / "clinic.key"
    save_key(key, secret)
    return key


def test_status_log_and_a_device_lost_mid_recording(tmp_path, make_flash, split, capsys):
    """status and log over the pty; then the device stops while `record` runs: the CLI
    says so within about a second of the last EMG, exit 6, no session file."""
    flash = make_flash("button", with_package=False, stream_raw=True)
    port = SerialPort(pty=True)
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=21), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=1.0)
    ended: list[float] = []
    runner = threading.Thread(target=lambda: (rig.run(9.0), ended.append(time.monotonic())),
                              daemon=True)
    key = _provisioned(flash, tmp_path)  # before power-on: the device reads it at boot
    runner.start()
    capsys.readouterr()
    assert cli.main(["status", "--port", port.path]) == 0
    st = capsys.readouterr().out
    assert "mode      button" in st and "MODEL" in st and "battery" in st
    assert cli.main(["log", "--port", port.path, "--tail", "5"]) == 0
    assert "boot" in capsys.readouterr().out
    out = tmp_path / "lost.session.csv"
    rc = cli.main(["-q", "record", "--port", port.path, "--key-file", str(key), "--out",
                   str(out)])
    done = time.monotonic()
    runner.join(timeout=30)
    assert rc == cli.EXIT_DEVICE
    line = _one_line(capsys.readouterr().err)
    # whichever notices first: the port's error, the EMG's silence or the link's
    assert "went away" in line or "no EMG" in line or "sent nothing" in line, line
    assert ended and done - ended[0] < 2.5  # noticed within about a second
    assert not out.exists() and not list(tmp_path.glob(".lost*"))


def test_ctrl_c_during_record_restores_the_mode_and_writes_nothing(tmp_path, make_flash,
                                                                   split, capsys):
    flash = make_flash("button", with_package=False, stream_raw=True)
    port = SerialPort(pty=True)
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=22), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=1.0)
    key = _provisioned(flash, tmp_path)
    runner = threading.Thread(target=lambda: rig.run(14.0), daemon=True)
    runner.start()
    try:
        _ctrl_c_during_record(port, key, tmp_path, capsys)
    finally:  # the emulated device must not run on into the next tests
        rig.stop()
        runner.join(timeout=30)


def _ctrl_c_during_record(port, key, tmp_path, capsys) -> None:
    import _thread

    from host.devlink import DeviceLink, SerialTransport

    pressed: list[float] = []

    def ctrl_c() -> None:
        time.sleep(4.0)  # mid-protocol: the tendon host-commanded, the file half written
        pressed.append(time.monotonic())
        _thread.interrupt_main()
    threading.Thread(target=ctrl_c, daemon=True).start()
    out = tmp_path / "c.session.csv"
    rc = cli.main(["-q", "record", "--port", port.path, "--key-file", str(key), "--out",
                   str(out)])
    assert rc == cli.EXIT_INTERRUPTED and pressed
    assert time.monotonic() - pressed[0] < 1.0
    assert "interrupted; nothing written" in _one_line(capsys.readouterr().err)
    assert not out.exists() and not list(tmp_path.glob(".c.session*"))
    with DeviceLink(SerialTransport(port.path), key=key.read_bytes()) as dev:
        assert dev.mode() == "button"  # not left host-commanded


def test_replay_without_the_recordings_says_where_it_looked(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    gone = tmp_path / "no-recordings"
    res = subprocess.run([sys.executable, "-m", "hil.demo", "--build", str(tmp_path / "b")],
                         cwd=root, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "ORTHOSIS_DATA": str(gone)})
    assert res.returncode == 3
    line = _one_line(res.stderr)
    assert str(gone) in line and "ORTHOSIS_DATA" in line


def test_clinic_with_its_http_port_taken_is_one_line_and_makes_nothing(tmp_path):
    """`orthosis clinic` when 127.0.0.1:PORT is taken (a second clinic, another program):
    one line that says what to do, exit 5, and no workdir made. It once printed uvicorn's
    traceback, exit 1, after making the workdir's sessions/, models/, checks/."""
    import socket
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        res = subprocess.run([sys.executable, "-m", "host.cli", "clinic", "--port", NO_PORT,
                              "--workdir", str(tmp_path / "clinic"), "--http-port", str(port)],
                             cwd=tmp_path, capture_output=True, text=True, timeout=60,
                             env={**os.environ, "PYTHONPATH": str(root)})
    finally:
        blocker.close()
    line = _one_line(res.stderr)
    assert res.returncode == cli.EXIT_OUTPUT, (res.returncode, line)
    assert f"127.0.0.1:{port}" in line and "--http-port" in line, line
    assert not (tmp_path / "clinic").exists()


def test_record_notices_a_device_that_hangs_with_its_port_open(tmp_path, make_flash, split,
                                                               capsys):
    """The firmware hangs mid-protocol (Rig.inject F_HANG: the watchdog resets it) and the
    USB port stays, as a board's does: no read ever fails. `record` ends within about a
    second of the last frame, one line that does not nest, exit 6, nothing written. It
    once waited for the 5 s answer timeout of the request in flight (a KEEPALIVE)."""
    flash = make_flash("button", with_package=False, stream_raw=True)
    key = _provisioned(flash, tmp_path)
    port = SerialPort(pty=True)
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=23), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, max_speed=1.0)
    runner = threading.Thread(target=lambda: rig.run(30.0), daemon=True)
    runner.start()
    try:
        _record_while_it_hangs(rig, port, key, tmp_path, capsys)
    finally:
        rig.stop()
        runner.join(timeout=30)


def _record_while_it_hangs(rig, port, key, tmp_path, capsys) -> None:
    from hil.rig import F_HANG

    hung: list[float] = []

    def hang() -> None:  # mid-recording: once the host is writing EMG rows (a loaded
        # machine may take longer than usual to get there; the bound is from the hang)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not any(
                p.stat().st_size > 4096 for p in tmp_path.glob(".h.session*")):
            time.sleep(0.05)
        time.sleep(0.5)
        hung.append(time.monotonic())
        rig.inject(F_HANG)
    threading.Thread(target=hang, daemon=True).start()
    out = tmp_path / "h.session.csv"
    rc = cli.main(["-q", "record", "--port", port.path, "--key-file", str(key), "--out",
                   str(out)])
    done = time.monotonic()
    rig.stop()
    line = _one_line(capsys.readouterr().err)
    assert hung and rc == cli.EXIT_DEVICE, (rc, line)
    assert done - hung[0] < 2.5, (done - hung[0], line)
    assert line.count("(") <= 2 and "did not answer in 5 s" not in line, line
    assert not out.exists() and not list(tmp_path.glob(".h.session*"))


def test_usage_errors_are_exit_2_before_anything_is_opened(tmp_path, capsys):
    """A device command with no device (no --port nor --ble, nor record's --myo nor
    deploy's --flash), or a --level that is no event-log level, is a usage error: exit 2,
    nothing opened. They were exit 6 "device unreachable" (and --level XZ went on to open
    the port)."""
    s = tmp_path / "s.session.csv"
    s.write_text("")
    for argv in (["status"], ["log"], ["provision"], ["record", "--out", str(tmp_path / "r")],
                 ["deploy", str(s), "--out", str(tmp_path / "m")],
                 ["log", "--port", NO_PORT, "--level", "XZ"]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "usage: orthosis" in err and NO_PORT not in err, (argv, err)
    assert "--port" in err and "I, W, E" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.session.csv"]
    ap = cli.parser()
    assert ap.parse_args(["log", "--port", NO_PORT, "--level", "we"]).level == "WE"
    assert ap.parse_args(["clinic"]).command == "clinic"  # the page connects later


def test_train_over_an_existing_output_is_refused_before_training(tmp_path, capsys):
    """`train --out EXISTING` without --force: exit 5 at once, before a session is read or
    a tree grown (it trained for the whole run, then refused)."""
    from host import data

    session = tmp_path / "s.session.csv"
    assert cli.main(["-q", "example", str(data.session_folder("12345-1")), "--out",
                     str(session)]) == 0
    (tmp_path / "model").mkdir()
    capsys.readouterr()
    assert cli.main(["train", str(session), "--out", str(tmp_path / "model")]) == cli.EXIT_OUTPUT
    got = capsys.readouterr()
    assert "trained" not in got.out and "already exists" in _one_line(got.err)
    assert cli.main(["example", str(data.session_folder("12345-1")), "--out",
                     str(session)]) == cli.EXIT_OUTPUT  # the same for a file
    assert list((tmp_path / "model").iterdir()) == []
