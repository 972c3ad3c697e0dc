"""Dataset loaders: real myo-readings files, a generated ChatEMG-style CSV, malformed input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from host import datasets as ds
from host import metrics
from host.datasets import (
    CLOSE,
    EMG_MODE_ENVELOPE,
    EMG_MODE_RAW,
    OPEN,
    RELAX,
    RecordingError,
    concat,
    dedupe_repeated_frames,
    load_myo_readings_file,
    load_myo_readings_session,
    load_roam_csv,
    slice_time,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MYO = DATA / "myo-readings"
SESSIONS = sorted(p.name for p in MYO.iterdir() if p.is_dir()) if MYO.is_dir() else []


def test_real_data_present() -> None:
    assert MYO.is_dir(), f"expected the shared data beside the repo at {MYO}"
    assert len(SESSIONS) == 12


# ------------------------------------------------------------------ real myo-readings


def test_load_real_file_12345_1_wrist_extension() -> None:
    rec = load_myo_readings_file(MYO / "12345-1" / "2.txt")
    assert len(rec) == 11940
    assert rec.emg.shape == (11940, 8)
    assert rec.emg_mode == EMG_MODE_RAW
    assert rec.rate_hz == 200.0
    assert "200 Hz" in rec.note
    assert rec.emg.dtype == np.int32
    assert rec.t_s[0] == 0.0
    assert rec.t_s[-1] == pytest.approx(11939 / 200)
    assert set(rec.labels.tolist()) == {0, 2}
    assert set(rec.intent.tolist()) == {RELAX, OPEN}
    # label alternates every ~5 s: first rest run is 999 samples, 12 runs in all
    runs = np.flatnonzero(np.diff(rec.labels)) + 1
    assert runs.tolist()[:3] == [999, 1998, 2998]
    assert runs.size == 11
    assert rec.emg.min() == -128 and rec.emg.max() == 127


def test_first_rows_of_real_file() -> None:
    rec = load_myo_readings_file(MYO / "12345-1" / "2.txt")
    # 2.txt starts "-8,-4,0,1,-1,1,-1,-6,0" / "1,9,-3,-5,-2,0,1,1,0"
    assert rec.emg[0].tolist() == [-8, -4, 0, 1, -1, 1, -1, -6]
    assert rec.emg[1].tolist() == [1, 9, -3, -5, -2, 0, 1, 1]
    assert rec.labels[:2].tolist() == [0, 0]


def test_load_real_session_and_binary_events() -> None:
    sess = load_myo_readings_session(MYO / "12345-1")
    assert sorted(sess) == [0, 2, 7]
    assert [len(sess[g]) for g in (0, 2, 7)] == [11925, 11940, 11935]
    assert set(sess[0].intent.tolist()) == {RELAX}
    assert set(sess[7].intent.tolist()) == {RELAX, CLOSE}
    # binary command space: wrist extension gives open/close events, fist gives none
    for g, n_events in ((0, 0), (2, 11), (7, 0)):
        lab = metrics.intent_to_label(sess[g].intent)
        assert len(metrics.events(lab, sess[g].t_s)) == n_events


@pytest.mark.parametrize("session", SESSIONS)
def test_every_real_session_loads(session: str) -> None:
    sess = load_myo_readings_session(MYO / session)
    for g, rec in sess.items():
        assert 11900 <= len(rec) <= 12500
        assert rec.emg.min() >= -128 and rec.emg.max() <= 127
        assert set(rec.labels.tolist()) <= {0, g}
        if g != 0:
            assert set(rec.labels.tolist()) == {0, g}
            changes = np.flatnonzero(np.diff(rec.labels)) + 1
            assert changes.size == 11  # 12 runs of ~5 s


def test_session_missing_file(tmp_path: Path) -> None:
    (tmp_path / "0.txt").write_text("1,2,3,4,5,6,7,8,0\n")
    with pytest.raises(FileNotFoundError, match="2.txt"):
        load_myo_readings_session(tmp_path)


# ----------------------------------------------------------- malformed myo-readings

GOOD = "1,-2,3,-4,5,-6,7,-8,0\n"


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def assert_error(
    exc: pytest.ExceptionInfo[RecordingError], path: Path, line: int, msg: str
) -> None:
    err = exc.value
    assert isinstance(err, ValueError)
    assert err.path == path and err.line == line
    assert str(err).startswith(f"{path}:{line}: ")
    assert re.search(msg, str(err)), str(err)


@pytest.mark.parametrize(
    ("body", "line", "msg"),
    [
        (GOOD + GOOD + "1,2,3,4,5,6,7,0\n", 3, r"expected 9 columns .* got 8"),
        (GOOD + "1,2,3,4,5,6,7,8,9,0\n", 2, r"expected 9 columns .* got 10"),
        (GOOD + "1,2,x,4,5,6,7,8,0\n", 2, r"column 3: 'x' is not an integer"),
        (GOOD + "1,2,3,4,5,6,7,1.5,0\n", 2, r"column 8: '1.5' is not an integer"),
        (GOOD * 3 + "1,2,3,128,5,6,7,8,0\n", 4, r"column 4: 128 out of int8 range"),
        (GOOD + "-129,2,3,4,5,6,7,8,0\n", 2, r"column 1: -129 out of int8 range"),
        (GOOD * 4 + "1,2,3,4,5,6,7,8,5\n", 5, r"unknown label 5"),
        (GOOD + "1,2,3,4,5,6,7,8,7\n", 2, r"label 7 not expected in a gesture-2 file"),
        (GOOD + "\n" + GOOD, 2, r"blank line"),
        ("", 1, r"empty file"),
        ("\n\n", 1, r"empty file"),
    ],
)
def test_myo_malformed(tmp_path: Path, body: str, line: int, msg: str) -> None:
    p = write(tmp_path, "2.txt", body)
    with pytest.raises(RecordingError) as exc:
        load_myo_readings_file(p)
    assert_error(exc, p, line, msg)


def test_myo_tolerates_crlf_and_no_final_newline(tmp_path: Path) -> None:
    p = write(tmp_path, "7.txt", "1,2,3,4,5,6,7,8,0\r\n-1,-2,-3,-4,-5,-6,-7,-8,7")
    rec = load_myo_readings_file(p)
    assert rec.labels.tolist() == [0, 7]
    assert rec.intent.tolist() == [RELAX, CLOSE]
    assert rec.t_s.tolist() == [0.0, 0.005]


# --------------------------------------------------------- ChatEMG / ROAM fixture

HEADER = ",gt,time_elapsed,current_time,current_task," + ",".join(f"emg{i}" for i in range(8))


def write_chatemg_csv(
    path: Path,
    seed: int = 0,
    frames_per_phase: int = 100,
    raw: bool = False,
) -> tuple[int, list[int]]:
    """Write a realistic ChatEMG-style CSV.

    Envelope mode (default): 50 Hz mode-0x01 frames logged at ~100 Hz rows, each frame on
    1..3 consecutive rows (mostly 2), times with ~0.3 ms jitter, gt cycling relax, open,
    relax, close. Raw mode: one row per 200 Hz int8 sample (the later ROAM-EMG release).
    Returns (number of distinct frames, per-frame gt).
    """
    rng = np.random.default_rng(seed)
    phases = [RELAX, OPEN, RELAX, CLOSE]
    lines = [HEADER]
    row = 0
    t = 2.030869245
    row_dt = 0.005 if raw else 0.01
    frame_gt: list[int] = []
    prev = None
    base = {RELAX: 30, OPEN: 250, CLOSE: 120}
    for gt in phases:
        for _ in range(frames_per_phase):
            if raw:
                emg = rng.integers(-128, 128, size=8)
                reps = 1
            else:
                emg = base[gt] + rng.integers(-20, 60, size=8)
                while prev is not None and np.array_equal(emg, prev):
                    emg = emg + 1
                reps = int(rng.choice([1, 2, 2, 2, 2, 2, 3]))
            prev = emg
            frame_gt.append(gt)
            for _ in range(reps):
                ms = int(round((t - 2.030869245) * 1000))
                stamp = 20230328142052470 + ms  # yyyymmddHHMMSSmmm (no carry; fixture only)
                cells = [str(row), str(gt), repr(t), str(stamp), "None"] + [
                    str(int(v)) for v in emg
                ]
                lines.append(",".join(cells))
                row += 1
                t += row_dt + float(rng.normal(0.0, 0.0003))
    path.write_text("\n".join(lines) + "\n")
    return len(frame_gt), frame_gt


def test_roam_envelope_rate_mode_and_dedupe(tmp_path: Path) -> None:
    p = tmp_path / "p1_1.csv"
    n_frames, frame_gt = write_chatemg_csv(p)
    rec = load_roam_csv(p)
    assert rec.emg_mode == EMG_MODE_ENVELOPE
    assert rec.rate_hz == pytest.approx(100.0, rel=0.01)
    assert rec.t_s[0] == 0.0
    assert len(rec) > n_frames
    assert set(rec.labels.tolist()) == {RELAX, OPEN, CLOSE}
    assert np.array_equal(rec.labels, rec.intent)
    d = dedupe_repeated_frames(rec)
    assert len(d) == n_frames == 400
    assert d.labels.tolist() == frame_gt
    assert d.rate_hz == pytest.approx(50.0, rel=0.05)
    assert "deduped" in d.note
    assert np.all(np.any(d.emg[1:] != d.emg[:-1], axis=1))


def test_roam_dedupe_collapses_genuine_repeat(tmp_path: Path) -> None:
    # the documented caveat: two genuinely identical consecutive frames become one
    body = (
        HEADER
        + "\n"
        + "\n".join(
            f"{i},0,{2.0 + 0.02 * i},{20230328142052470 + 20 * i},None," + "30,31,32,33,34,35,36,37"
            for i in range(2)
        )
        + "\n"
        + f"2,0,2.04,20230328142052510,None,{','.join(['40'] * 8)}\n"
    )
    p = write(tmp_path, "r.csv", body)
    d = dedupe_repeated_frames(load_roam_csv(p))
    assert len(d) == 2


def test_roam_raw_200hz(tmp_path: Path) -> None:
    p = tmp_path / "raw.csv"
    write_chatemg_csv(p, raw=True, frames_per_phase=50)
    rec = load_roam_csv(p)
    assert rec.emg_mode == EMG_MODE_RAW
    assert rec.rate_hz == pytest.approx(200.0, rel=0.01)
    assert len(rec) == 200
    assert rec.emg.min() >= -128 and rec.emg.max() <= 127


def roam_row(
    i: int, gt: str = "0", t: str | None = None, emg: str = "28,75,32,29,30,23,100,41"
) -> str:
    t = t if t is not None else repr(2.0 + 0.01 * i)
    return f"{i},{gt},{t},{20230328142052470 + 10 * i},None,{emg}"


def roam(*rows: str) -> str:
    return "\n".join([HEADER, *rows]) + "\n"


@pytest.mark.parametrize(
    ("body", "line", "msg"),
    [
        (roam(roam_row(0), roam_row(1), "2,0,2.02,1,None,1,2,3"), 4, r"expected 13 columns, got 8"),
        (
            roam(roam_row(0), roam_row(1, emg="1,2,3,4,5,6,7,abc")),
            3,
            r"emg7: 'abc' is not an integer",
        ),
        (roam(roam_row(0), roam_row(1, t="soon")), 3, r"time_elapsed: 'soon' is not a number"),
        (roam(roam_row(0), roam_row(1, gt="open")), 3, r"gt: 'open' is not an integer"),
        (roam(roam_row(0), roam_row(1), roam_row(2, gt="3")), 4, r"unknown gt label 3"),
        (roam(roam_row(0), roam_row(1), roam_row(2, t="2.005")), 4, r"not after previous"),
        (roam(roam_row(0), roam_row(1), roam_row(2, t="2.01")), 4, r"not after previous"),
        (
            roam(
                roam_row(0, emg="1,-2,3,4,5,6,7,8"),
                roam_row(1),
                roam_row(2, emg="1,2,3,4,5,6,7,300"),
            ),
            4,
            r"out of int8 range for raw mode",
        ),
        (roam(roam_row(0), roam_row(1, emg="1,2,3,4,5,6,7,70000")), 3, r"out of uint16 range"),
        (roam(roam_row(0), "", roam_row(2)), 3, r"blank line"),
        ("", 1, r"empty file"),
        (HEADER + "\n", 2, r"no data rows"),
        (roam(roam_row(0)), 2, r"at least two data rows"),
        (",gt,time_elapsed,emg0\n0,0,1.0,5\n", 1, r"header lacks column"),
    ],
)
def test_roam_malformed(tmp_path: Path, body: str, line: int, msg: str) -> None:
    p = write(tmp_path, "bad.csv", body)
    with pytest.raises(RecordingError) as exc:
        load_roam_csv(p)
    assert_error(exc, p, line, msg)


# ----------------------------------------------------------------- combinators


def test_concat_makes_time_continuous() -> None:
    a = load_myo_readings_file(MYO / "12345-1" / "0.txt")
    b = load_myo_readings_file(MYO / "12345-1" / "2.txt")
    c = concat([a, b])
    assert len(c) == 11925 + 11940
    assert np.all(np.diff(c.t_s) > 0)
    assert c.t_s[11925] - c.t_s[11924] == pytest.approx(0.005)
    assert c.t_s[-1] == pytest.approx((11925 + 11940 - 1) / 200)
    assert c.source.count(" + ") == 1
    assert np.array_equal(c.labels[11925:], b.labels)
    # concat of slices restores continuity from the slice's own start
    s = concat([slice_time(b, 10.0, 11.0), slice_time(b, 30.0, 31.0)])
    assert s.t_s[0] == pytest.approx(10.0)
    assert s.t_s[200] == pytest.approx(11.0)


def test_concat_rejects_mixed_modes(tmp_path: Path) -> None:
    env = tmp_path / "e.csv"
    write_chatemg_csv(env, frames_per_phase=10)
    myo = load_myo_readings_file(MYO / "12345-1" / "0.txt")
    with pytest.raises(ValueError, match="emg modes"):
        concat([myo, load_roam_csv(env)])
    with pytest.raises(ValueError):
        concat([])


def test_slice_time_half_open() -> None:
    rec = load_myo_readings_file(MYO / "12345-1" / "7.txt")
    s = slice_time(rec, 5.0, 10.0)
    assert len(s) == 1000
    assert s.t_s[0] == pytest.approx(5.0)
    assert s.t_s[-1] == pytest.approx(9.995)
    assert np.array_equal(s.emg, rec.emg[1000:2000])
    assert len(slice_time(rec, 100.0, 200.0)) == 0
    with pytest.raises(ValueError):
        slice_time(rec, 2.0, 1.0)


def test_recording_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="emg must be"):
        ds.Recording(
            emg=np.zeros((3, 7), dtype=np.int32),
            labels=np.zeros(3, dtype=np.int32),
            intent=np.zeros(3, dtype=np.int8),
            t_s=np.arange(3.0),
            rate_hz=200.0,
            emg_mode=EMG_MODE_RAW,
            source="x",
        )
