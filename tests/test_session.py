"""The project's session format: round trip, appending while recording, crash tolerance,
malformed files named by file and line, and import of the public formats."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from host import datasets as ds
from host import labels as lb
from host import session as se
from host.datasets import RecordingError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MYO = DATA / "myo-readings"

META = {"subject": "S01", "date": "2025-03-04", "arm": "right",
        "armband_orientation": "LED to the back of the hand", "firmware_version": "0.1.0",
        "model_version": None, "emg_mode": 3, "rate_hz": 200.0}
HEADER_LINES = 1 + len(se.REQUIRED_META)  # magic + metadata; the column header follows


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _rows(n: int, device: bool = True, rate: float = 200.0, seed: int = 0) -> list[tuple]:
    rng = np.random.default_rng(seed)
    out = []
    states = list(lb.DEVICE_NAMES.values())
    for i in range(n):
        ins = ("relax", "open", "close")[(i // 50) % 3]
        dev = states[(i // 70) % 4] if device else None
        out.append((i / rate, rng.integers(-128, 128, 8).tolist(), ins, dev,
                    round(float(rng.uniform(0, 20)), 3) if device else None,
                    round(float(rng.uniform(-1, 40)), 3) if device else None))
    return out


def _write(path: Path, rows: list[tuple], meta: dict | None = None) -> Path:
    with se.SessionWriter(path, meta or META) as w:
        for r in rows:
            w.append(*r)
    return path


def test_round_trip_with_device(tmp_path: Path) -> None:
    rows = _rows(600)
    s = se.read_session(_write(tmp_path / "a.session.csv", rows))
    assert len(s) == 600 and s.has_device and s.name == "a"
    assert s.rec.emg_mode == ds.EMG_MODE_RAW and s.rec.rate_hz == 200.0
    assert s.rec.emg.tolist() == [r[1] for r in rows]
    assert [lb.INSTRUCTION_NAMES[int(v)] for v in s.instruction] == [r[2] for r in rows]
    assert [lb.DEVICE_NAMES[int(v)] for v in s.device] == [r[3] for r in rows]
    np.testing.assert_allclose(s.position_mm, [r[4] for r in rows])
    np.testing.assert_allclose(s.force_n, [r[5] for r in rows])
    np.testing.assert_allclose(s.rec.t_s, [r[0] for r in rows], atol=1e-6)
    for k in se.REQUIRED_META:
        assert s.meta[k] == META[k]
    # dumps() of what was read reproduces the file byte for byte
    assert se.dumps(s).split("\n", HEADER_LINES)[-1] == \
        (tmp_path / "a.session.csv").read_text().split("\n", HEADER_LINES)[-1]


def test_round_trip_without_device(tmp_path: Path) -> None:
    s = se.read_session(_write(tmp_path / "b.session.csv", _rows(300, device=False)))
    assert not s.has_device
    assert np.all(s.device == lb.NO_DEVICE)
    assert np.all(np.isnan(s.position_mm)) and np.all(np.isnan(s.force_n))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.lists(st.integers(0, 65535), min_size=8, max_size=8),
                          st.sampled_from(["relax", "open", "close"]),
                          st.sampled_from(list(lb.DEVICE_NAMES.values())),
                          st.floats(-5, 30, allow_nan=False), st.floats(-20, 90, allow_nan=False)),
                min_size=1, max_size=40))
def test_round_trip_property(tmp_path_factory, rows) -> None:
    path = tmp_path_factory.mktemp("prop") / "p.session.csv"
    meta = dict(META, emg_mode=1, rate_hz=50.0)
    with se.SessionWriter(path, meta) as w:
        for i, (emg, ins, dev, x, f) in enumerate(rows):
            w.append(i / 50.0, emg, ins, dev, round(x, 3), round(f, 3))
    s = se.read_session(path)
    assert s.rec.emg.tolist() == [r[0] for r in rows]
    assert [lb.DEVICE_NAMES[int(d)] for d in s.device] == [r[2] for r in rows]
    np.testing.assert_allclose(s.force_n, [round(r[4], 3) for r in rows], atol=1e-9)


def test_writer_loses_at_most_the_last_second_on_a_crash(tmp_path: Path) -> None:
    """Rows reach the disk without close(): what a reader sees while the recorder is still
    running (or after it died) lags the last appended row by less than a second."""
    clock = Clock()
    path = tmp_path / "live.session.csv"
    w = se.SessionWriter(path, META, clock=clock)
    worst = 0.0
    for r in _rows(1200):  # 6 s at 200 Hz, wall clock in step with session time
        clock.t = r[0]
        w.append(*r)
        if int(r[0] * 200) % 37 == 0:
            text = path.read_text()
            on_disk = text.count("\n") - HEADER_LINES - 1
            seen_t = 0.0 if on_disk <= 0 else float(text.rstrip("\n").rsplit("\n", 1)[1]
                                                      .split(",")[0])
            worst = max(worst, r[0] - seen_t)
    assert 0.0 < worst <= 1.0
    # a crash mid-row leaves a line without newline: the reader drops it and says so
    with open(path, "a") as f:
        f.write("5.999,1,2,3")
    s = se.read_session(path)
    assert "interrupted write" in s.rec.note
    assert s.rec.t_s[-1] > 6.0 - 1.0
    w.close()


def test_writer_refuses_bad_rows_and_existing_files(tmp_path: Path) -> None:
    path = tmp_path / "w.session.csv"
    with se.SessionWriter(path, META) as w:
        w.append(0.0, [0] * 8, "relax", "extended", 0.0, 0.0)
        with pytest.raises(ValueError, match="not after"):
            w.append(0.0, [0] * 8, "relax", "extended", 0.0, 0.0)
        with pytest.raises(ValueError, match="emg must be"):
            w.append(0.1, [0] * 7, "relax", "extended", 0.0, 0.0)
        with pytest.raises(ValueError, match="unknown instruction"):
            w.append(0.1, [0] * 8, "grip", "extended", 0.0, 0.0)
        with pytest.raises(ValueError, match="every row or on none"):
            w.append(0.1, [0] * 8, "relax")
    with pytest.raises(FileExistsError):
        se.SessionWriter(path, META)
    assert len(se.read_session(path)) == 1


def _good(tmp_path: Path) -> Path:
    return _write(tmp_path / "g.session.csv", _rows(20))


def _edit(path: Path, line: int, new: str | None) -> Path:
    lines = path.read_text().split("\n")
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    path.write_text("\n".join(lines))
    return path


FIRST_ROW = HEADER_LINES + 2  # line number of the first data row
ROW = FIRST_ROW + 5


@pytest.mark.parametrize("name, line, new, pattern", [
    ("wrong column count", ROW, "0.025,1,2,3,4,5,6,7,8,open,extended,1.0", r"expected 13 columns"),
    ("non-numeric cell", ROW, "0.025,1,2,x3,4,5,6,7,8,open,extended,1.0,2.0", r"emg2: 'x3'"),
    ("non-numeric time", ROW, "abc,1,2,3,4,5,6,7,8,open,extended,1.0,2.0", r"t_s: 'abc'"),
    ("non-monotonic time", ROW, "0.001,1,2,3,4,5,6,7,8,open,extended,1.0,2.0", r"not after"),
    ("unknown label", ROW, "0.025,1,2,3,4,5,6,7,8,grip,extended,1.0,2.0",
     r"unknown instruction 'grip'"),
    ("unknown device state", ROW, "0.025,1,2,3,4,5,6,7,8,open,flying,1.0,2.0",
     r"unknown device state 'flying'"),
    ("device on some rows", ROW, "0.025,1,2,3,4,5,6,7,8,open,,,", r"every row or on none"),
    ("missing force", ROW, "0.025,1,2,3,4,5,6,7,8,open,extended,1.0,", r"force_n: ''"),
    ("emg out of range", ROW, "0.025,1,2,3,4,5,6,7,300,open,extended,1.0,2.0", r"out of range"),
    ("blank line", ROW, "", r"blank line"),
    ("bad magic", 1, "# something else", r"not an orthosis session"),
    ("bad version", 1, "# orthosis-session 9", r"unknown session format version"),
    ("bad metadata JSON", 2, "# subject: S01", r"not a JSON value"),
    ("bad column header", FIRST_ROW - 1, "t,emg0", r"column header must be"),
    ("bad emg_mode", 8, "# emg_mode: 2", r"emg_mode must be 1 or 3"),
    ("rate contradicts time", 9, "# rate_hz: 50.0", r"rate_hz 50.0 contradicts"),
])
def test_malformed_file_names_file_and_line(tmp_path, name, line, new, pattern) -> None:
    path = _edit(_good(tmp_path), line, new)
    with pytest.raises(RecordingError) as ei:
        se.read_session(path)
    err = ei.value
    assert err.path == path and err.line == line, (name, str(err))
    assert str(err).startswith(f"{path}:{line}: ")
    assert re.search(pattern, str(err)), str(err)


def test_missing_metadata_and_empty_file(tmp_path: Path) -> None:
    path = _edit(_good(tmp_path), 5, None)  # drop "# armband_orientation: ..."
    with pytest.raises(RecordingError, match=r":9: header lacks metadata \['armband_orientation'"):
        se.read_session(path)
    empty = tmp_path / "e.session.csv"
    empty.write_text("")
    with pytest.raises(RecordingError, match=r"e.session.csv:1: empty file"):
        se.read_session(empty)
    header_only = tmp_path / "h.session.csv"
    header_only.write_text(se._header(META))
    with pytest.raises(RecordingError, match=r":11: no data rows"):
        se.read_session(header_only)


# --------------------------------------------------------------------- load_any / import


def test_load_any_reads_a_myo_readings_folder_as_one_session() -> None:
    s = se.load_any(MYO / "12345-1")
    assert s.subject == "12345" and s.name == "12345-1" and s.meta["arm"] == "right"
    assert not s.has_device and s.rec.emg_mode == ds.EMG_MODE_RAW
    parts = ds.load_myo_readings_session(MYO / "12345-1")
    assert len(s) == sum(len(r) for r in parts.values())
    assert set(np.unique(s.instruction).tolist()) == {ds.RELAX, ds.OPEN, ds.CLOSE}


def test_load_any_reads_a_gesture_file_and_a_roam_csv(tmp_path: Path) -> None:
    s = se.load_any(MYO / "21547-2" / "2.txt")
    assert s.name == "21547-2-2" and len(s) > 10_000
    csv = tmp_path / "chat.csv"
    lines = [",gt,time_elapsed,current_time,current_task," + ",".join(ds.ROAM_EMG_COLUMNS)]
    for i in range(200):  # 100 Hz rows, each 50 Hz envelope frame twice
        frame = [100 + (i // 2) % 7 + c for c in range(8)]
        lines.append(f"{i},{(i // 50) % 3},{i / 100:.3f},0,task," + ",".join(map(str, frame)))
    csv.write_text("\n".join(lines) + "\n")
    r = se.load_any(csv, {"subject": "P9"})
    assert r.subject == "P9" and r.rec.emg_mode == ds.EMG_MODE_ENVELOPE
    assert len(r) == 100 and abs(r.rec.rate_hz - 50.0) < 1.0  # repeats collapsed
    # a bad cell in a public format is named by file and line too
    lines[7] = lines[7].replace(",task,", ",task,x")
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"chat.csv:8: "):
        se.load_any(csv)


def test_write_session_is_atomic_and_refuses_overwrite(tmp_path: Path) -> None:
    s = se.protocol_session(MYO / "12345-1", repeats=1)
    p = se.write_session(tmp_path / "x.session.csv", s)
    back = se.read_session(p)
    assert back.has_device and len(back) == len(s)
    assert back.device.tolist() == s.device.tolist()
    np.testing.assert_allclose(back.position_mm, s.position_mm)
    with pytest.raises(FileExistsError):
        se.write_session(p, s)
    assert [q.name for q in tmp_path.iterdir()] == ["x.session.csv"]  # no temp left
