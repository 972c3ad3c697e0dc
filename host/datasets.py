"""Loaders for public EMG recordings, validated at the boundary.

Every loader returns a :class:`Recording` and raises :class:`RecordingError` (a
``ValueError`` naming the file and the 1-based line) for malformed input. Nothing past the
loaders needs to re-check shapes, ranges or time order.

Formats (see ``shared/DESIGN.md``, "Public data formats worth reading"):

* myo-readings-dataset (``data/myo-readings/<participant>-<session>/<gesture>.txt``):
  comma-separated lines of 8 signed bytes (raw EMG mode ``0x03``) and a label; no time
  column. The label alternates between 0 (rest) and the file's gesture every 5 s.
* ROAM-EMG / ChatEMG CSV: header ``,gt,time_elapsed,current_time,current_task,emg0..emg7``
  (leading unnamed pandas index column); ``gt`` 0 relax, 1 open, 2 close. The rate and the
  EMG mode are read from the data, never assumed.

Label spaces: ``Recording.labels`` keeps each dataset's native codes; ``Recording.intent``
maps them to the common intent codes :data:`RELAX`, :data:`OPEN`, :data:`CLOSE` (the same
codes as ROAM ``gt``). The device's binary command space (open vs. close) is in
:mod:`host.metrics`.
"""

from __future__ import annotations

import csv
import math
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

# Intent codes (identical to ROAM-EMG ``gt``).
RELAX = 0
OPEN = 1
CLOSE = 2
INTENT_NAMES = {RELAX: "relax", OPEN: "open", CLOSE: "close"}

# Myo EMG modes (DESIGN.md, "Myo armband facts").
EMG_MODE_ENVELOPE = 0x01  # ~50 Hz, 8 x uint16 rectified/band-passed envelope
EMG_MODE_RAW = 0x03  # 200 Hz, 8 x int8

N_CHANNELS = 8
INT8_MIN, INT8_MAX = -128, 127
UINT16_MAX = 0xFFFF

# myo-readings-dataset
MYO_READINGS_RATE_HZ = 200.0
MYO_READINGS_REST = 0
MYO_READINGS_WRIST_EXTENSION = 2
MYO_READINGS_FIST = 7
MYO_READINGS_GESTURES = (MYO_READINGS_REST, MYO_READINGS_WRIST_EXTENSION, MYO_READINGS_FIST)
MYO_READINGS_TO_INTENT = {
    MYO_READINGS_REST: RELAX,
    MYO_READINGS_WRIST_EXTENSION: OPEN,
    MYO_READINGS_FIST: CLOSE,
}
MYO_READINGS_RATE_NOTE = (
    "myo-readings has no time column: rate_hz is the dataset's documented 200 Hz "
    "(raw mode 0x03) and t_s = index / rate_hz; the true per-sample timing is unknown"
)

# ROAM-EMG / ChatEMG
ROAM_GT = {RELAX, OPEN, CLOSE}
ROAM_EMG_COLUMNS = tuple(f"emg{i}" for i in range(N_CHANNELS))
ROAM_REQUIRED_COLUMNS = ("gt", "time_elapsed", *ROAM_EMG_COLUMNS)


class RecordingError(ValueError):
    """Malformed recording: ``str(err)`` is ``"<path>:<line>: <message>"``.

    ``line`` is 1-based and counts every physical line (a CSV header is line 1). An empty
    file is reported at line 1.
    """

    def __init__(self, path: str | Path, line: int, message: str) -> None:
        self.path = Path(path)
        self.line = int(line)
        self.message = message
        super().__init__(f"{self.path}:{self.line}: {message}")


@dataclass(frozen=True)
class Recording:
    """One EMG recording, one row per sample (or per frame after de-duplication).

    Attributes:
        emg: ``(n, 8)`` int32 channel values (int8 range for mode 0x03, uint16 for 0x01).
        labels: ``(n,)`` int32 dataset-native label codes.
        intent: ``(n,)`` int8 intent codes (:data:`RELAX`, :data:`OPEN`, :data:`CLOSE`).
        t_s: ``(n,)`` float64 sample times in seconds, strictly increasing.
        rate_hz: nominal sample rate (documented, or inferred from the median time step).
        emg_mode: :data:`EMG_MODE_ENVELOPE` (0x01) or :data:`EMG_MODE_RAW` (0x03).
        source: where the samples came from (file path, or several joined by ``" + "``).
        note: free-text caveats (assumed rate, rebased times, de-duplication, ...).
        folded_rows: logged rows folded into the frame before them (ChatEMG's 100 Hz rows
            repeating 50 Hz frames, :func:`dedupe_repeated_frames`).
    """

    emg: np.ndarray
    labels: np.ndarray
    intent: np.ndarray
    t_s: np.ndarray
    rate_hz: float
    emg_mode: int
    source: str
    note: str = ""
    folded_rows: int = 0

    def __post_init__(self) -> None:
        n = self.emg.shape[0]
        if self.emg.ndim != 2 or self.emg.shape[1] != N_CHANNELS:
            raise ValueError(f"emg must be (n, {N_CHANNELS}), got {self.emg.shape}")
        for name in ("labels", "intent", "t_s"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise ValueError(f"{name} must be ({n},), got {arr.shape}")
        if self.emg_mode not in (EMG_MODE_ENVELOPE, EMG_MODE_RAW):
            raise ValueError(f"unknown emg_mode {self.emg_mode:#04x}")
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate_hz must be positive and finite, got {self.rate_hz}")
        if n > 1 and not np.all(np.diff(self.t_s) > 0):
            raise ValueError("t_s must be strictly increasing")

    def __len__(self) -> int:
        return int(self.emg.shape[0])

    @property
    def duration_s(self) -> float:
        """Covered time: ``n`` samples of ``1 / rate_hz`` each."""
        return len(self) / self.rate_hz

    @property
    def span_s(self) -> float:
        """Time the samples actually span: first to last, plus one median step (the last
        sample's own period); a recording with gaps spans more than ``duration_s``."""
        n = len(self)
        if n < 2:
            return n / self.rate_hz
        return float(self.t_s[-1] - self.t_s[0] + np.median(np.diff(self.t_s)))

    @property
    def mean_rate_hz(self) -> float:
        """Samples per second over :attr:`span_s` (``rate_hz`` is the typical step's)."""
        return len(self) / self.span_s if len(self) else self.rate_hz


# --------------------------------------------------------------------------- helpers


def _parse_int(path: Path, line: int, cell: str, what: str, lo: int = -(2**31),
               hi: int = 2**31 - 1) -> int:
    """An integer cell within [lo, hi] (by default what an int32 column holds)."""
    s = cell.strip()
    try:
        v = int(s)
    except ValueError:
        raise RecordingError(path, line, f"{what}: {cell[:40]!r} is not an integer") from None
    if not lo <= v <= hi:
        raise RecordingError(path, line, f"{what}: {s[:40]} is outside {lo}..{hi}")
    return v


def _parse_float(path: Path, line: int, cell: str, what: str) -> float:
    try:
        v = float(cell.strip())
    except ValueError:
        raise RecordingError(path, line, f"{what}: {cell!r} is not a number") from None
    if not math.isfinite(v):
        raise RecordingError(path, line, f"{what}: {cell!r} is not finite")
    return v


MAX_FILE_BYTES = 1 << 30  # a day of 200 Hz raw EMG as text is about 0.6 GB


def read_text(path: Path) -> str:
    """A recording's text: a regular file (a FIFO or a device would block or never end),
    at most MAX_FILE_BYTES, UTF-8, or RecordingError naming the line."""
    try:
        st = path.stat()
    except OSError as e:
        raise FileNotFoundError(f"{path}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise RecordingError(path, 1, "not a regular file (a pipe, device or socket)")
    if st.st_size > MAX_FILE_BYTES:
        raise RecordingError(path, 1, f"{st.st_size} bytes: larger than any recording "
                                      f"({MAX_FILE_BYTES} bytes)")
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise RecordingError(path, line, f"not UTF-8 text (byte {raw[e.start]:#04x})") from None


def physical_lines(text: str) -> list[str]:
    """Lines as an editor numbers them: split at \\n only (a stray \\r, \\f or U+2028 is
    text, not a line break), a \\r before the \\n dropped."""
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [ln[:-1] if ln.endswith("\r") else ln for ln in lines]


def _csv_cells(path: Path, lineno: int, text: str) -> list[str]:
    """One physical line's CSV cells (a quoted field never spans lines: line numbers stay
    the editor's)."""
    try:
        return next(csv.reader([text]), [])
    except csv.Error as e:
        raise RecordingError(path, lineno, f"not CSV: {e}") from None


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of every line; trailing blank lines are dropped, inner ones kept."""
    lines = physical_lines(read_text(path))
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise RecordingError(path, 1, "empty file")
    return list(enumerate(lines, start=1))


def _check_emg_range(path: Path, line_numbers: Sequence[int], emg: np.ndarray) -> int:
    """Infer the EMG mode from the values and check they fit it; return the mode.

    Any negative value means raw mode 0x03, which must then fit int8 (-128..127). All
    non-negative means envelope mode 0x01 (must fit uint16). A non-negative record that also
    fits 0..127 is still taken as the envelope: real raw EMG always swings negative.
    """
    if np.any(emg < 0):
        bad = np.flatnonzero(np.any((emg < INT8_MIN) | (emg > INT8_MAX), axis=1))
        if bad.size:
            r = int(bad[0])
            raise RecordingError(
                path,
                line_numbers[r],
                f"value out of int8 range for raw mode 0x03 (negative values present): "
                f"{emg[r].tolist()}",
            )
        return EMG_MODE_RAW
    bad = np.flatnonzero(np.any(emg > UINT16_MAX, axis=1))
    if bad.size:
        r = int(bad[0])
        raise RecordingError(
            path,
            line_numbers[r],
            f"value out of uint16 range for envelope mode 0x01: {emg[r].tolist()}",
        )
    return EMG_MODE_ENVELOPE


# --------------------------------------------------------------------- myo-readings


def load_myo_readings_file(path: str | Path) -> Recording:
    """Load one myo-readings-dataset ``<gesture>.txt`` file.

    Each line is ``e1,...,e8,label``: 8 signed bytes (raw mode 0x03) and a label in
    {0, 2, 7}. When the file name is one of those gestures, labels must be 0 or that
    gesture. There is no time column: ``rate_hz`` is the documented 200 Hz and
    ``t_s = index / 200`` (see :data:`MYO_READINGS_RATE_NOTE`).

    Raises:
        RecordingError: empty file, blank inner line, not 9 columns, non-integer cell,
            EMG value outside -128..127, unknown or unexpected label.
    """
    path = Path(path)
    try:
        gesture: int | None = int(path.stem)
    except ValueError:
        gesture = None
    if gesture is not None and gesture in MYO_READINGS_GESTURES:
        allowed = {MYO_READINGS_REST, gesture}
    else:
        allowed = set(MYO_READINGS_GESTURES)

    rows: list[list[int]] = []
    numbers: list[int] = []
    for lineno, text in _data_lines(path):
        if not text.strip():
            raise RecordingError(path, lineno, "blank line inside the data")
        cells = text.split(",")
        if len(cells) != N_CHANNELS + 1:
            raise RecordingError(
                path, lineno, f"expected {N_CHANNELS + 1} columns (8 EMG + label), got {len(cells)}"
            )
        vals = [_parse_int(path, lineno, c, f"column {i + 1}") for i, c in enumerate(cells)]
        for i, v in enumerate(vals[:N_CHANNELS]):
            if not INT8_MIN <= v <= INT8_MAX:
                raise RecordingError(
                    path, lineno, f"column {i + 1}: {v} out of int8 range for raw mode 0x03"
                )
        label = vals[N_CHANNELS]
        if label not in MYO_READINGS_TO_INTENT:
            raise RecordingError(
                path, lineno, f"unknown label {label} (known: {sorted(MYO_READINGS_TO_INTENT)})"
            )
        if label not in allowed:
            raise RecordingError(
                path, lineno, f"label {label} not expected in a gesture-{gesture} file"
            )
        rows.append(vals)
        numbers.append(lineno)

    a = np.asarray(rows, dtype=np.int32)
    labels = a[:, N_CHANNELS].copy()
    intent = np.vectorize(MYO_READINGS_TO_INTENT.__getitem__, otypes=[np.int8])(labels)
    n = a.shape[0]
    return Recording(
        emg=np.ascontiguousarray(a[:, :N_CHANNELS]),
        labels=labels,
        intent=intent.astype(np.int8),
        t_s=np.arange(n, dtype=np.float64) / MYO_READINGS_RATE_HZ,
        rate_hz=MYO_READINGS_RATE_HZ,
        emg_mode=EMG_MODE_RAW,
        source=str(path),
        note=MYO_READINGS_RATE_NOTE,
    )


def load_myo_readings_session(folder: str | Path) -> dict[int, Recording]:
    """Load ``0.txt``, ``2.txt`` and ``7.txt`` of one session folder, keyed by gesture id.

    Other files in the folder are ignored. Raises ``FileNotFoundError`` if one is missing.
    """
    folder = Path(folder)
    out: dict[int, Recording] = {}
    for g in MYO_READINGS_GESTURES:
        p = folder / f"{g}.txt"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing gesture file in session {folder.name}")
        out[g] = load_myo_readings_file(p)
    return out


# ------------------------------------------------------------------ ROAM / ChatEMG


def load_roam_csv(path: str | Path) -> Recording:
    """Load a ROAM-EMG / ChatEMG CSV.

    Columns are found by name in the header (``gt``, ``time_elapsed``, ``emg0..emg7``
    required; the unnamed index, ``current_time`` and ``current_task`` are ignored). Every
    row must have as many cells as the header. ``gt`` must be 0, 1 or 2 (also the intent).

    The rate is ``1 / median(diff(time_elapsed))``; times are rebased so the first row is at
    0 s. The EMG mode is inferred from the values (see ``_check_emg_range``): negatives
    mean raw 0x03 (int8 enforced), otherwise envelope 0x01 (uint16 enforced). ChatEMG
    100 Hz rows repeat 50 Hz frames; :func:`dedupe_repeated_frames` collapses them.

    Raises:
        RecordingError: empty file, missing columns, no or only one data row, wrong cell
            count, non-numeric cell, unknown ``gt``, time not strictly increasing, value
            out of range for the inferred mode.
    """
    path = Path(path)
    numbered = _data_lines(path)
    header = [h.strip() for h in _csv_cells(path, *numbered[0])]
    missing = [c for c in ROAM_REQUIRED_COLUMNS if c not in header]
    if missing:
        raise RecordingError(path, 1, f"header lacks column(s) {missing}: {header}")
    i_gt = header.index("gt")
    i_t = header.index("time_elapsed")
    i_emg = [header.index(c) for c in ROAM_EMG_COLUMNS]

    gts: list[int] = []
    times: list[float] = []
    emg_rows: list[list[int]] = []
    numbers: list[int] = []
    for lineno, text in numbered[1:]:
        row = _csv_cells(path, lineno, text)
        if not row or all(not c.strip() for c in row):
            raise RecordingError(path, lineno, "blank line inside the data")
        if len(row) != len(header):
            raise RecordingError(path, lineno, f"expected {len(header)} columns, got {len(row)}")
        gt = _parse_int(path, lineno, row[i_gt], "gt")
        if gt not in ROAM_GT:
            raise RecordingError(path, lineno, f"unknown gt label {gt} (known: 0, 1, 2)")
        t = _parse_float(path, lineno, row[i_t], "time_elapsed")
        if times and not t > times[-1]:
            raise RecordingError(
                path, lineno, f"time_elapsed {t!r} not after previous {times[-1]!r}"
            )
        emg_rows.append([_parse_int(path, lineno, row[i], header[i]) for i in i_emg])
        gts.append(gt)
        times.append(t)
        numbers.append(lineno)

    if not gts:
        raise RecordingError(path, 2, "no data rows after the header")
    if len(gts) < 2:
        raise RecordingError(path, numbers[0], "need at least two data rows to infer the rate")

    emg = np.asarray(emg_rows, dtype=np.int64)
    mode = _check_emg_range(path, numbers, emg)
    t_raw = np.asarray(times, dtype=np.float64)
    rate = float(1.0 / np.median(np.diff(t_raw)))
    labels = np.asarray(gts, dtype=np.int32)
    return Recording(
        emg=emg.astype(np.int32),
        labels=labels,
        intent=labels.astype(np.int8),
        t_s=t_raw - t_raw[0],
        rate_hz=rate,
        emg_mode=mode,
        source=str(path),
        note=(
            f"rate inferred from median time step ({rate:.3f} Hz); mode {mode:#04x} inferred "
            f"from values; t_s rebased (first time_elapsed {t_raw[0]!r} s)"
        ),
    )


def dedupe_repeated_frames(rec: Recording) -> Recording:
    """Collapse runs of consecutive identical 8-channel rows into one frame each.

    ChatEMG logs at ~100 Hz while mode 0x01 delivers ~50 Hz frames, so each frame appears
    on one to several consecutive rows (usually twice, not always). Each run keeps its
    first row (time, label, intent). ``rate_hz`` is re-inferred from the kept times.

    Caveat: a frame that genuinely repeats the previous frame's 8 values is
    indistinguishable from a logging repeat and is collapsed too (rare for envelope data,
    where 8 identical uint16 values in a row are unlikely, but possible at rest or when
    channels saturate).
    """
    n = len(rec)
    if n == 0:
        return rec
    keep = np.ones(n, dtype=bool)
    keep[1:] = np.any(rec.emg[1:] != rec.emg[:-1], axis=1)
    t = rec.t_s[keep]
    rate = float(1.0 / np.median(np.diff(t))) if t.size > 1 else rec.rate_hz
    removed = int(n - keep.sum())
    note = f"{rec.note}; " if rec.note else ""
    return replace(
        rec,
        emg=rec.emg[keep],
        labels=rec.labels[keep],
        intent=rec.intent[keep],
        t_s=t,
        rate_hz=rate,
        note=f"{note}deduped {removed} repeated rows of {n}; rate re-inferred {rate:.3f} Hz",
        folded_rows=rec.folded_rows + removed,
    )


# ------------------------------------------------------------------- combinators


def concat(recs: Iterable[Recording]) -> Recording:
    """Join recordings end to end with continuous time.

    Each recording after the first is shifted so that its first sample falls one nominal
    period (``1 / rate_hz`` of the first recording) after the previous one's last sample;
    spacing inside each recording is kept. All recordings must share ``emg_mode``, and
    their rates must agree within 5 % (inferred rates jitter). ``labels`` stay
    dataset-native, so mixing datasets mixes label spaces; ``intent`` is comparable.
    """
    recs = list(recs)
    if not recs:
        raise ValueError("concat needs at least one recording")
    first = recs[0]
    for r in recs[1:]:
        if r.emg_mode != first.emg_mode:
            raise ValueError(f"cannot concat emg modes {first.emg_mode:#04x} and {r.emg_mode:#04x}")
        if abs(r.rate_hz - first.rate_hz) > 0.05 * first.rate_hz:
            raise ValueError(f"cannot concat rates {first.rate_hz} Hz and {r.rate_hz} Hz")
    period = 1.0 / first.rate_hz
    times: list[np.ndarray] = []
    for r in recs:
        if len(r) == 0:
            continue
        if not times:
            times.append(r.t_s.copy())  # the first non-empty recording keeps its times
        else:
            times.append(r.t_s - r.t_s[0] + float(times[-1][-1]) + period)
    sources = [r.source for r in recs]
    notes = sorted({r.note for r in recs if r.note})
    return Recording(
        emg=np.concatenate([r.emg for r in recs]),
        labels=np.concatenate([r.labels for r in recs]),
        intent=np.concatenate([r.intent for r in recs]),
        t_s=np.concatenate(times) if times else np.zeros(0),
        rate_hz=first.rate_hz,
        emg_mode=first.emg_mode,
        source=" + ".join(sources),
        note="; ".join(["concatenated, time made continuous", *notes]),
        folded_rows=sum(r.folded_rows for r in recs),
    )


def slice_time(rec: Recording, t0: float, t1: float) -> Recording:
    """Samples with ``t0 <= t_s < t1`` (half-open); times are kept, not rebased."""
    if t1 < t0:
        raise ValueError(f"slice_time: t1 ({t1}) < t0 ({t0})")
    m = (rec.t_s >= t0) & (rec.t_s < t1)
    return replace(rec, emg=rec.emg[m], labels=rec.labels[m], intent=rec.intent[m], t_s=rec.t_s[m])
