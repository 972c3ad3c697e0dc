"""`make replay` end to end into a scratch build folder: a training and a test recording
(shipped session names or paths, either EMG mode), streamed into the firmware at their
native rate, frame for frame equal to the offline evaluation."""

import json

import numpy as np

from hil import demo
from host import datasets as ds
from host import evaluate as ev
from host import session as se


def test_demo_scores_the_commands_the_firmware_issued(tmp_path, capsys):
    assert demo.main(["--session", "78945-1", "--build", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "report.json").read_text())
    assert "every frame" in out  # the firmware's commands and p_open equal the offline run's
    assert all(report["frame_for_frame"].values())
    assert report["summary"] == report["offline_summary"]  # the same metrics either way
    s = report["summary"]
    # ~60 s at 50 Hz really went through the device: one telemetry record per EMG frame
    # (a frame lost or doubled on the way would show here), to within a second of frames
    assert abs(report["test_frames"] - 50 * report["test_s"]) <= 50, report["test_frames"]
    assert s["n_frames"] == report["test_frames"]
    # accuracy by its definition: the share of frames whose command equals the ground
    # truth, i.e. the confusion matrix's diagonal over its total (every frame counted once)
    (cc, co), (oc, oo) = s["confusion"]
    assert cc + co + oc + oo == report["test_frames"]
    assert report["accuracy"] == s["accuracy"] == (cc + oo) / report["test_frames"]
    # and better than a constant: always the more frequent ground truth would score
    # max(row) / total; this healthy subject's classifier does by 15 points and more
    # (96 % against 75 % on this session)
    majority = max(cc + co, oc + oo) / report["test_frames"]
    assert report["accuracy"] > majority + 0.15, (report["accuracy"], majority)
    # events: each ground-truth change judged once, "ok" exactly for the correct ones, a
    # latency for each of those within the 0.85 s window the metric allows
    assert report["events"] == s["n_events"] == len(s["event_reasons"]) >= 4  # cues
    assert report["correct_events"] == s["event_reasons"].count("ok") == len(s["latencies_s"])
    assert all(0.0 <= x <= s["window_s"] == 0.85 for x in s["latencies_s"])
    assert report["correct_events"] >= report["events"] - 1  # at most one event missed
    # what `make demo` prints is the report's numbers
    assert f"accuracy        {100 * report['accuracy']:.1f} %" in out
    assert f"correct events  {report['correct_events']}/{report['events']}" in out
    assert report["offline_agreement"] == 1.0  # firmware == host on the same stream
    # no fault while the stream ran: only the boot's (no conversion, no frame yet) and the
    # EMG timeout once the replay ended (boot:ms.us FAULT NAME)
    for line in report["faults_logged"]:
        ms = int(line.split()[0].split(":")[1].split(".")[0])
        name = line.split()[-1]
        assert ms < 1000 * demo.BOOT_TO_STREAM_S or (
            name == "EMG_TIMEOUT" and ms >= 1000 * report["test_s"]), line
    # the speed is the emulated time over the wall time the run took: positive and finite
    # whatever else the machine runs (its value is not pinned: it depends on the load)
    assert 0 < report["speed_x"] < float("inf") and report["cpu_s"]["firmware"] > 0
    assert (tmp_path / "flash" / "package" / "forest.bin").exists()  # auto: compact
    assert report["backend"] == "compact"
    assert not list((tmp_path / "flash").rglob("core/*.py"))  # the device gets .mpy only


def test_cross_session_replay_with_the_donning_calibrated_on_the_device_config(tmp_path,
                                                                             capsys):
    """Train on one shipped session, test on another donning of the same participant,
    calibrated from its first cycles (host.evidence's split), rotated by 2 electrodes:
    the map the host computes goes into config.json and the device applies it."""
    cal, test = demo.donning_from_start("21547-2")
    rot_cal = tmp_path / "cal.session.csv"
    rot_test = tmp_path / "test.session.csv"
    for s, p in ((cal, rot_cal), (test, rot_test)):
        r = s.rec
        rotated = se.from_recording(ds.Recording(
            emg=np.roll(r.emg, 2, axis=1), labels=r.labels, intent=r.intent, t_s=r.t_s,
            rate_hz=r.rate_hz, emg_mode=r.emg_mode, source=r.source), {"subject": "21547",
                                                                       "name": p.stem})
        se.write_session(p, rotated)
    assert demo.main(["--train", "21547-1", "--test", str(rot_test), "--calibration",
                      str(rot_cal), "--build", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    rep = json.loads((tmp_path / "b" / "report.json").read_text())
    assert all(rep["frame_for_frame"].values()), rep["frame_for_frame"]
    assert any(d.startswith("shift 2 ") for d in rep["donning"]), rep["donning"]
    assert "donning calibration on the device: shift 2" in out
    assert rep["correct_events"] >= rep["events"] // 2  # the rotation undone, not scrambled


def test_mode_0x01_recordings_replay_at_their_rate(tmp_path, capsys):
    """Envelope-mode (0x01, 50 Hz) recordings in the ROAM-EMG CSV format: trained and
    streamed as such, the firmware computes the mode-0x01 features."""
    paths = []
    for name in ("12345-1", "12345-2"):
        s = se.load_any(demo.DATA / name)
        X, idx = ev.recording_frames(s.rec)  # the 200 ms envelope as the armband's values
        gt = s.rec.intent[idx]
        t = s.rec.t_s[idx]
        p = tmp_path / f"{name}.csv"
        rows = [",gt,time_elapsed,current_time,current_task," + ",".join(ds.ROAM_EMG_COLUMNS)]
        rows += [f"{k},{int(g)},{tt:.4f},0,t," + ",".join(str(int(v)) for v in x)
                 for k, (g, tt, x) in enumerate(zip(gt, t, X, strict=True))]
        p.write_text("\n".join(rows) + "\n")
        paths.append(p)
    assert demo.main(["--train", str(paths[0]), "--test", str(paths[1]), "--build",
                      str(tmp_path / "b")]) == 0
    rep = json.loads((tmp_path / "b" / "report.json").read_text())
    assert rep["emg_mode"] == 0x01 and 49.0 < rep["rate_hz"] < 51.0
    assert rep["features"]["kind"] == "frame_td"
    assert all(rep["frame_for_frame"].values()), rep["frame_for_frame"]
    assert rep["test_frames"] > 8000 and rep["events"] > 10
