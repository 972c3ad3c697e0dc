"""The project's own session format: reader, writer, and import of the public formats.

One session is one UTF-8 text file (``*.session.csv``), described in
``docs/session-format.md``::

    # orthosis-session 1
    # subject: "S01"
    # date: "2025-03-04T10:15:00+01:00"
    # arm: "right"
    # armband_orientation: "thickest part of the forearm, LED towards the back of the hand"
    # firmware_version: "0.1.0"
    # model_version: null
    # emg_mode: 3
    # rate_hz: 200.0
    t_s,emg0,emg1,emg2,emg3,emg4,emg5,emg6,emg7,instruction,device,position_mm,force_n
    0.000000,-8,-4,0,1,-1,1,-1,-6,relax,extended,0.000,0.412
    ...

Metadata lines are ``# key: <JSON value>``; then one fixed column header; then one row per
EMG sample (mode 0x03) or frame (mode 0x01). The recorder appends rows and flushes at least
every half second, so a crash loses at most the last second; a last line without its
newline is an interrupted write and is dropped (and said so in the note).

Every reader returns a :class:`Session` and raises :class:`host.datasets.RecordingError`
(``"<file>:<line>: <message>"``) for malformed input. :func:`load_any` also reads the two
public formats (myo-readings folders or gesture files, ROAM-EMG / ChatEMG CSV).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from host import datasets as ds
from host import labels as lb
from host.datasets import Recording, RecordingError

MAGIC = "# orthosis-session"
VERSION = 1
SUFFIX = ".session.csv"
COLUMNS = (
    "t_s", *ds.ROAM_EMG_COLUMNS, "instruction", "device", "position_mm", "force_n",
)
REQUIRED_META = (
    "subject", "date", "arm", "armband_orientation", "firmware_version", "model_version",
    "emg_mode", "rate_hz",
)
TEXT_META = ("subject", "date", "arm", "armband_orientation", "firmware_version",
             "model_version")
RATE_TOLERANCE = 0.10  # declared rate vs median time step
FLUSH_S = 0.5  # the writer's longest unflushed span (wall or session time)

# myo-readings-dataset facts (shared/data/myo-readings/SOURCE.md)
MYO_READINGS_ARM = "right"
MYO_READINGS_ORIENTATION = "thickest part of the forearm, LED towards the back of the hand"


@dataclass(frozen=True)
class Session:
    """One session: the EMG recording plus what the device and the protocol did.

    Attributes:
        rec: the EMG (``rec.intent`` holds the per-row instruction: relax/open/close codes
            of :mod:`host.datasets`; ``rec.labels`` the same codes).
        device: ``(n,)`` int8 device state (:mod:`host.labels` codes), ``NO_DEVICE``
            where the device was not operating.
        position_mm, force_n: ``(n,)`` float64, NaN where the device was not operating.
        meta: the header metadata (``REQUIRED_META`` and any other keys).
    """

    rec: Recording
    device: np.ndarray
    position_mm: np.ndarray
    force_n: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.rec)
        for name in ("device", "position_mm", "force_n"):
            a = getattr(self, name)
            if a.shape != (n,):
                raise ValueError(f"{name} must be ({n},), got {a.shape}")

    def __len__(self) -> int:
        return len(self.rec)

    @property
    def instruction(self) -> np.ndarray:
        return self.rec.intent

    @property
    def has_device(self) -> bool:
        return bool(len(self) and np.all(self.device != lb.NO_DEVICE))

    @property
    def name(self) -> str:
        """``meta["name"]``, else the source file's name without ``.session.csv``."""
        if self.meta.get("name"):
            return str(self.meta["name"])
        base = Path(self.rec.source.split(" + ")[0]).name
        return base[: -len(SUFFIX)] if base.endswith(SUFFIX) else Path(base).stem

    @property
    def subject(self) -> str:
        s = self.meta.get("subject")
        return str(s) if s is not None else "?"


def from_recording(rec: Recording, meta: dict[str, Any]) -> Session:
    """A session without the device around a loaded public recording."""
    n = len(rec)
    full: dict[str, Any] = dict.fromkeys(REQUIRED_META)
    full.update(meta)
    full["emg_mode"] = rec.emg_mode
    full["rate_hz"] = float(rec.rate_hz)
    return Session(
        rec=rec,
        device=np.full(n, lb.NO_DEVICE, dtype=np.int8),
        position_mm=np.full(n, np.nan),
        force_n=np.full(n, np.nan),
        meta=full,
    )


# --------------------------------------------------------------------------- writing


def _header(meta: dict[str, Any]) -> str:
    lines = [f"{MAGIC} {VERSION}"]
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"session metadata lacks {missing}")
    keys = list(REQUIRED_META) + sorted(k for k in meta if k not in REQUIRED_META)
    for k in keys:
        if not k.isidentifier():
            raise ValueError(f"metadata key {k!r} is not an identifier")
        lines.append(f"# {k}: {json.dumps(meta[k], sort_keys=True, allow_nan=False)}")
    lines.append(",".join(COLUMNS))
    return "\n".join(lines) + "\n"


def _num(v: float | None) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def _row(t_s: float, emg: Sequence[int], instruction: int, device: int,
         position_mm: float | None, force_n: float | None) -> str:
    dev = "" if device == lb.NO_DEVICE else lb.DEVICE_NAMES[device]
    return (f"{t_s:.6f},{','.join(str(int(v)) for v in emg)},"
            f"{lb.INSTRUCTION_NAMES[instruction]},{dev},{_num(position_mm)},{_num(force_n)}\n")


def _check_meta(meta: dict[str, Any]) -> None:
    if meta.get("emg_mode") not in (ds.EMG_MODE_ENVELOPE, ds.EMG_MODE_RAW):
        raise ValueError(f"emg_mode must be 1 or 3, got {meta.get('emg_mode')!r}")
    r = meta.get("rate_hz")
    if isinstance(r, bool) or not isinstance(r, int | float) or not (r > 0 and math.isfinite(r)):
        raise ValueError(f"rate_hz must be a positive number, got {r!r}")
    for k in TEXT_META:
        if k in meta and meta[k] is not None and not isinstance(meta[k], str):
            raise ValueError(f"{k} must be a string or null, got {meta[k]!r}")


class SessionWriter:
    """Record a session as it happens: header first, then one :meth:`append` per row.

    The file is created exclusively (an existing file is never overwritten). Rows are
    validated before they are written, so the file stays readable; the writer flushes and
    fsyncs whenever ``flush_s`` of wall-clock or session time has passed since the last
    flush, so a crash loses at most that much (the format promises at most one second).

        with SessionWriter(path, meta) as w:
            w.append(t_s, emg, "open", "retracting", position_mm, force_n)
    """

    def __init__(self, path: str | Path, meta: dict[str, Any], *, flush_s: float = FLUSH_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        _check_meta(meta)
        self.path = Path(path)
        self.meta = dict(meta)
        self.flush_s = float(flush_s)
        self._clock = clock
        self._mode = int(meta["emg_mode"])
        self._lo, self._hi = ((ds.INT8_MIN, ds.INT8_MAX) if self._mode == ds.EMG_MODE_RAW
                              else (0, ds.UINT16_MAX))
        self._last_t: float | None = None
        self._device: bool | None = None
        self.rows = 0
        # owner-only, as `import` writes them: a session is health data
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        self._f: TextIO = open(fd, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._f.write(_header(self.meta))
        self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._flushed_wall = self._clock()
        self._flushed_t = self._last_t

    def append(self, t_s: float, emg: Sequence[int], instruction: int | str,
               device: int | str | None = None, position_mm: float | None = None,
               force_n: float | None = None) -> None:
        t = float(t_s)
        if not math.isfinite(t) or (self._last_t is not None and not t > self._last_t):
            raise ValueError(f"t_s {t!r} not after the previous row's {self._last_t!r}")
        vals = [int(v) for v in emg]
        if len(vals) != ds.N_CHANNELS or any(not self._lo <= v <= self._hi for v in vals):
            raise ValueError(f"emg must be {ds.N_CHANNELS} values in {self._lo}..{self._hi}, "
                             f"got {list(emg)}")
        ins = lb.INSTRUCTION_CODES.get(instruction, instruction) if isinstance(
            instruction, str) else int(instruction)
        if ins not in lb.INSTRUCTION_NAMES:
            raise ValueError(f"unknown instruction {instruction!r}")
        if device is None or device == "":
            dev = lb.NO_DEVICE
        else:
            dev = lb.DEVICE_CODES.get(device, -2) if isinstance(device, str) else int(device)
            if dev not in lb.DEVICE_NAMES:
                raise ValueError(f"unknown device state {device!r}")
        has = dev != lb.NO_DEVICE
        if self._device is None:
            self._device = has
        elif self._device != has:
            raise ValueError("device state must be given on every row or on none")
        if has and (position_mm is None or force_n is None):
            raise ValueError("position_mm and force_n are required while the device operates")
        if not has and (position_mm is not None or force_n is not None):
            raise ValueError("position_mm and force_n only exist while the device operates")
        self._f.write(_row(t, vals, ins, dev, position_mm, force_n))
        self._last_t = t
        self.rows += 1
        if (self._clock() - self._flushed_wall >= self.flush_s
                or self._flushed_t is None or t - self._flushed_t >= self.flush_s):
            self._sync()

    def close(self) -> None:
        if not self._f.closed:
            self._sync()
            self._f.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def dumps(session: Session) -> str:
    """The whole session as text in the project's format."""
    meta = dict(session.meta)
    meta["emg_mode"] = int(session.rec.emg_mode)
    meta["rate_hz"] = float(session.rec.rate_hz)
    _check_meta(meta)
    parts = [_header(meta)]
    rec = session.rec
    for i, (t, row) in enumerate(zip(rec.t_s.tolist(), rec.emg.tolist(), strict=True)):
        dev = int(session.device[i])
        has = dev != lb.NO_DEVICE
        parts.append(_row(t, row, int(rec.intent[i]), dev,
                          float(session.position_mm[i]) if has else None,
                          float(session.force_n[i]) if has else None))
    return "".join(parts)


def write_session(path: str | Path, session: Session, *, overwrite: bool = False) -> Path:
    """Write atomically (a temporary file beside ``path``, then a rename): a failure
    leaves nothing behind. Refuses to replace an existing file unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists")
    text = dumps(session)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- reading


def _first_bad(values: Iterable[str], ok: Callable[[str], bool]) -> int:
    for k, v in enumerate(values):
        if not ok(v):
            return k
    return -1


def _is_float(s: str) -> bool:
    try:
        return math.isfinite(float(s))
    except ValueError:
        return False


def _is_int(s: str) -> bool:
    """An integer an EMG column can hold (int64: numpy parses the column as that)."""
    try:
        return -(2**63) <= int(s) < 2**63
    except ValueError:
        return False


def read_session(path: str | Path) -> Session:
    """Read a session file in the project's format (see the module docstring).

    Raises:
        RecordingError: empty file, not a session file, unknown version, bad or missing
            metadata, wrong column header, wrong column count, non-numeric cell, time not
            strictly increasing, unknown instruction or device state, device state on some
            rows only, position/force missing while the device operates (or present while
            it does not), EMG out of range for the mode, declared rate contradicting the
            time column, no data rows.
    """
    path = Path(path)
    text = ds.read_text(path)
    if not text.strip():
        raise RecordingError(path, 1, "empty file")
    lines = text.split("\n")
    note = ""
    if lines[-1] == "":
        lines.pop()
    else:
        note = (f"last line {len(lines)} had no newline (an interrupted write) and was "
                f"dropped: {lines[-1][:40]!r}")
        lines.pop()
    if not lines:
        raise RecordingError(path, 1, "empty file")
    first = lines[0].rstrip("\r")
    if not first.startswith(MAGIC):
        raise RecordingError(path, 1, f"not an orthosis session: first line must be "
                             f"'{MAGIC} {VERSION}', got {first[:40]!r}")
    version = first[len(MAGIC):].strip()
    if version != str(VERSION):
        raise RecordingError(path, 1, f"unknown session format version {version!r} "
                             f"(this reader knows {VERSION})")
    meta: dict[str, Any] = {}
    meta_line: dict[str, int] = {}
    k = 1
    while k < len(lines) and lines[k].startswith("#"):
        entry = lines[k][1:].strip()
        key, sep, value = entry.partition(":")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise RecordingError(path, k + 1, f"metadata line must be '# key: <JSON>', got "
                                 f"{lines[k][:60]!r}")
        if key in meta:
            raise RecordingError(path, k + 1, f"metadata key {key!r} given twice")
        try:
            meta[key] = json.loads(value)
        except ValueError:
            raise RecordingError(path, k + 1, f"metadata {key}: {value.strip()!r} is not "
                                 "a JSON value (strings need double quotes)") from None
        meta_line[key] = k + 1
        k += 1
    if k >= len(lines):
        raise RecordingError(path, k + 1 if k < len(lines) else k,
                             "no column header after the metadata")
    header_line = k + 1
    header = [h.strip() for h in lines[k].rstrip("\r").split(",")]
    if tuple(header) != COLUMNS:
        raise RecordingError(path, header_line, f"column header must be {','.join(COLUMNS)}; "
                             f"got {lines[k][:120]!r}")
    missing = [m for m in REQUIRED_META if m not in meta]
    if missing:
        raise RecordingError(path, header_line, f"header lacks metadata {missing}")
    try:
        _check_meta(meta)
    except ValueError as e:
        key = next((m for m in ("emg_mode", "rate_hz", *TEXT_META) if m in str(e)), "emg_mode")
        raise RecordingError(path, meta_line.get(key, header_line), str(e)) from None
    mode = int(meta["emg_mode"])
    rate = float(meta["rate_hz"])

    ncol = len(COLUMNS)
    body = lines[k + 1:]
    numbers = list(range(k + 2, len(lines) + 1))
    if "\r" in text:
        body = [ln.rstrip("\r") for ln in body]
    if any(ln.startswith("#") for ln in body):  # annotations inside the data
        keep = [i for i, ln in enumerate(body) if not ln.startswith("#")]
        body = [body[i] for i in keep]
        numbers = [numbers[i] for i in keep]
    rows = [ln.split(",") for ln in body]
    bad = next((i for i, r in enumerate(rows) if len(r) != ncol), -1)
    if bad >= 0:
        if not body[bad].strip():
            raise RecordingError(path, numbers[bad], "blank line inside the data")
        raise RecordingError(path, numbers[bad],
                             f"expected {ncol} columns, got {len(rows[bad])}")
    if not rows:
        raise RecordingError(path, header_line + 1, "no data rows after the column header")

    cols = list(zip(*rows, strict=True))

    def fail(col: int, idx: int, what: str) -> RecordingError:
        return RecordingError(path, numbers[idx], f"{COLUMNS[col]}: {rows[idx][col]!r} {what}")

    try:
        t = np.array(cols[0], dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise ValueError
    except ValueError:
        raise fail(0, _first_bad(cols[0], _is_float), "is not a finite number") from None
    try:
        emg = np.array(cols[1:9], dtype=np.int64).T
    except (ValueError, OverflowError):
        for c in range(1, 9):
            bad = _first_bad(cols[c], _is_int)
            if bad >= 0:
                raise fail(c, bad, "is not an integer in the EMG range") from None
        raise
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise RecordingError(path, numbers[i], f"t_s {t[i]!r} not after the previous row's "
                             f"{t[i - 1]!r}")
    lo, hi = (ds.INT8_MIN, ds.INT8_MAX) if mode == ds.EMG_MODE_RAW else (0, ds.UINT16_MAX)
    out = np.any((emg < lo) | (emg > hi), axis=1)
    if np.any(out):
        i = int(np.flatnonzero(out)[0])
        raise RecordingError(path, numbers[i], f"EMG {emg[i].tolist()} out of range "
                             f"{lo}..{hi} for emg_mode {mode}")
    ins = _codes(path, numbers, rows, 9, lb.INSTRUCTION_CODES, "instruction")
    dev_codes = dict(lb.DEVICE_CODES)
    dev_codes[""] = lb.NO_DEVICE
    dev = _codes(path, numbers, rows, 10, dev_codes, "device state")
    has = dev != lb.NO_DEVICE
    if np.any(has != has[0]):
        i = int(np.flatnonzero(has != has[0])[0])
        raise RecordingError(path, numbers[i], "device state must be given on every row or "
                             f"on none (row 1 {'has' if has[0] else 'has none'})")
    pos = _optional(path, numbers, rows, 11, bool(has[0]))
    force = _optional(path, numbers, rows, 12, bool(has[0]))
    if len(t) > 1:
        step = float(np.median(dt))
        if abs(step * rate - 1.0) > RATE_TOLERANCE:
            raise RecordingError(path, meta_line["rate_hz"], f"rate_hz {rate} contradicts the "
                                 f"time column (median step {step:.6f} s = {1 / step:.2f} Hz)")
    rec = Recording(
        emg=emg.astype(np.int32),
        labels=ins.astype(np.int32),
        intent=ins.astype(np.int8),
        t_s=t,
        rate_hz=rate,
        emg_mode=mode,
        source=str(path),
        note=note,
    )
    return Session(rec=rec, device=dev.astype(np.int8), position_mm=pos, force_n=force,
                   meta=meta)


def _codes(path: Path, numbers: list[int], rows: list[list[str]], col: int,
           mapping: dict[str, int], what: str) -> np.ndarray:
    values = np.array([r[col].strip() for r in rows])
    uniq, inv = np.unique(values, return_inverse=True)
    lut = np.empty(len(uniq), dtype=np.int64)
    for u, name in enumerate(uniq.tolist()):
        if name not in mapping:
            i = int(np.flatnonzero(inv == u)[0])
            known = ", ".join(repr(m) for m in mapping if m)
            raise RecordingError(path, numbers[i], f"unknown {what} {name!r} (known: {known})")
        lut[u] = mapping[name]
    return lut[inv]


def _optional(path: Path, numbers: list[int], rows: list[list[str]], col: int,
              required: bool) -> np.ndarray:
    cells = [r[col].strip() for r in rows]
    if not required:
        bad = _first_bad(cells, lambda s: s == "")
        if bad >= 0:
            raise RecordingError(path, numbers[bad], f"{COLUMNS[col]} given while the device "
                                 "is not operating (device column blank)")
        return np.full(len(rows), np.nan)
    try:
        a = np.array(cells, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError
        return a
    except ValueError:
        bad = _first_bad(cells, _is_float)
        raise RecordingError(path, numbers[bad], f"{COLUMNS[col]}: {cells[bad]!r} is not a "
                             "finite number (required while the device operates)") from None


# --------------------------------------------------------------------- import, any format


def is_session_file(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC.encode()
    except OSError:
        return False


def _myo_meta(folder: Path) -> dict[str, Any]:
    participant, _, number = folder.name.partition("-")
    return {
        "subject": participant or folder.name,
        "session": number or None,
        "date": None,
        "arm": MYO_READINGS_ARM,
        "armband_orientation": MYO_READINGS_ORIENTATION,
        "firmware_version": None,
        "model_version": None,
        "name": folder.name,
        "imported_from": "myo-readings-dataset",
    }


def load_myo_folder(folder: Path) -> Session:
    """A myo-readings session folder as one session: rest (0), wrist extension (2) and fist
    (7) back to back with continuous time (the envelope runs across the joins, as it would
    on a device that saw the three recordings in a row)."""
    parts = ds.load_myo_readings_session(folder)
    rec = ds.concat(parts[g] for g in ds.MYO_READINGS_GESTURES)
    return from_recording(rec, _myo_meta(folder))


def load_any(path: str | Path, meta: dict[str, Any] | None = None) -> Session:
    """Read a session in any supported format, detected from the content:

    * a folder holding ``0.txt``, ``2.txt``, ``7.txt``: a myo-readings session;
    * a folder holding exactly one ``*.session.csv``: that session;
    * a file starting ``# orthosis-session``: the project's format;
    * a CSV whose header has ``gt`` and ``time_elapsed``: ROAM-EMG / ChatEMG (100 Hz
      ChatEMG rows repeating 50 Hz envelope frames are de-duplicated);
    * otherwise a myo-readings gesture file (``e1..e8,label`` lines).

    ``meta`` overrides header metadata (subject, arm, ...). Raises ``RecordingError``
    (file:line) for malformed input and ``FileNotFoundError`` for a missing path.
    """
    path = Path(path)
    extra = dict(meta or {})
    if path.is_dir():
        if all((path / f"{g}.txt").is_file() for g in ds.MYO_READINGS_GESTURES):
            s = load_myo_folder(path)
        else:
            found = sorted(path.glob(f"*{SUFFIX}"))
            if len(found) != 1:
                raise FileNotFoundError(
                    f"{path}: not a session folder (no 0.txt/2.txt/7.txt, and "
                    f"{len(found)} *{SUFFIX} files instead of one)")
            s = read_session(found[0])
    elif not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    elif not path.is_file():  # a pipe would block the first read, a device never end
        raise RecordingError(path, 1, "not a regular file (a pipe, device or socket)")
    elif is_session_file(path):
        s = read_session(path)
    else:
        with open(path, encoding="utf-8", errors="replace") as f:
            head = f.readline()
        cells = [c.strip() for c in head.split(",")]
        if "gt" in cells and "time_elapsed" in cells:
            rec = ds.load_roam_csv(path)
            if rec.emg_mode == ds.EMG_MODE_ENVELOPE and rec.rate_hz > 75.0:
                rec = ds.dedupe_repeated_frames(rec)
            s = from_recording(rec, {"subject": path.stem, "name": path.stem,
                                     "imported_from": "ROAM-EMG/ChatEMG CSV"})
        else:
            rec = ds.load_myo_readings_file(path)
            m = _myo_meta(path.parent)
            m["name"] = f"{path.parent.name}-{path.stem}"
            s = from_recording(rec, m)
    if s.rec.note:
        extra.setdefault("import_note", s.rec.note)
    if extra:
        s = replace(s, meta={**s.meta, **extra})
    return s


# ------------------------------------------------------ an example protocol session


PROTOCOL = (  # (instruction, device state, seconds): the paper's training protocol, once
    ("relax", "extended", 5.0),
    ("open", "extended", 2.0),
    ("open", "retracting", 1.5),
    ("open", "retracted", 3.0),
    ("relax", "retracted", 3.0),
    ("close", "retracted", 2.0),
    ("close", "extending", 1.5),
    ("relax", "extended", 4.5),
)


def protocol_session(folder: str | Path, repeats: int = 2, stroke_mm: float = 20.0,
                     seed: int = 0) -> Session:
    """A synthetic session shaped like the paper's training protocol with the device
    (about 22.5 s per repeat; ``repeats=2`` is the paper's 45 s), built from real Myo EMG
    of a myo-readings session: relax rows take rest samples, open rows wrist-extension
    samples, close rows fist samples, each read on sequentially (wrapping around) from the
    samples labelled so. The device state follows the protocol; position ramps over the
    stroke while retracting/extending and force is a plausible spring load plus noise.

    For demos, tests and the benchmark only: real EMG never saw this device."""
    folder = Path(folder)
    parts = ds.load_myo_readings_session(folder)
    pools = {
        "relax": np.concatenate([parts[0].emg, parts[2].emg[parts[2].labels == 0]]),
        "open": parts[2].emg[parts[2].labels == ds.MYO_READINGS_WRIST_EXTENSION],
        "close": parts[7].emg[parts[7].labels == ds.MYO_READINGS_FIST],
    }
    pos = dict.fromkeys(pools, 0)
    rate = ds.MYO_READINGS_RATE_HZ
    rng = np.random.default_rng(seed)
    emg_parts, ins, dev, x, force = [], [], [], [], []
    for _ in range(repeats):
        for instruction, state, seconds in PROTOCOL:
            n = int(round(seconds * rate))
            pool = pools[instruction]
            idx = (pos[instruction] + np.arange(n)) % len(pool)
            pos[instruction] = int(idx[-1]) + 1
            emg_parts.append(pool[idx])
            ins.append(np.full(n, lb.INSTRUCTION_CODES[instruction], dtype=np.int8))
            dev.append(np.full(n, lb.DEVICE_CODES[state], dtype=np.int8))
            ramp = np.arange(1, n + 1) / n
            xs = {"extended": np.zeros(n), "retracted": np.full(n, stroke_mm),
                  "retracting": stroke_mm * ramp, "extending": stroke_mm * (1 - ramp)}[state]
            x.append(xs)
            force.append(0.3 + 0.6 * xs + rng.normal(0.0, 0.2, n))
    emg = np.concatenate(emg_parts).astype(np.int32)
    instr = np.concatenate(ins)
    rec = Recording(
        emg=emg, labels=instr.astype(np.int32), intent=instr,
        t_s=np.arange(len(emg)) / rate, rate_hz=rate, emg_mode=ds.EMG_MODE_RAW,
        source=str(folder), note="synthetic protocol session from real myo-readings EMG",
    )
    meta = _myo_meta(folder)
    meta.update(name=f"{folder.name}-protocol", synthetic=True, imported_from=None,
                date="2025-01-01")
    return Session(rec=rec, device=np.concatenate(dev), position_mm=np.round(
        np.concatenate(x), 3), force_n=np.round(np.concatenate(force), 3), meta=meta)
