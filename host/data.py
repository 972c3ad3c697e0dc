"""Where the recordings are, and the split `make replay`, `make flash` and the tests use.

The public recordings are the myo-readings dataset (MIT; `../shared/data/myo-readings/`
beside the repository: one folder per session `<participant>-<session>`, gesture files
`0.txt` rest, `2.txt` wrist extension (open), `7.txt` fist). Point every command at
another copy, or at one's own recordings in the same layout, with ORTHOSIS_DATA=folder
(or `make replay DATA=folder`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from host import train
from host.datasets import (
    MYO_READINGS_FIST,
    MYO_READINGS_REST,
    MYO_READINGS_WRIST_EXTENSION,
    Recording,
    concat,
    load_myo_readings_session,
    slice_time,
)

ENV = "ORTHOSIS_DATA"
DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"
DATA = Path(os.environ.get(ENV) or DEFAULT)
GESTURES = (MYO_READINGS_REST, MYO_READINGS_WRIST_EXTENSION, MYO_READINGS_FIST)


class NoRecordings(FileNotFoundError):
    pass


def session_folder(session: str | Path, data: Path | None = None) -> Path:
    """A myo-readings session folder by name (under DATA) or path, or one error that says
    where the recordings were looked for and how to point elsewhere."""
    root = Path(data) if data is not None else DATA
    folder = Path(session) if Path(session).is_dir() else root / str(session)
    if not root.is_dir() and not Path(session).is_dir():
        raise NoRecordings(f"no recordings at {root}: put the myo-readings dataset there, or "
                           f"set {ENV}=FOLDER (README, 'Recordings')")
    missing = [g for g in GESTURES if not (folder / f"{g}.txt").is_file()]
    if missing:
        have = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise NoRecordings(f"{folder}: not a myo-readings session (needs "
                           f"{', '.join(f'{g}.txt' for g in GESTURES)}); sessions in {root}: "
                           f"{', '.join(have) or 'none'}")
    return folder


@dataclass
class Split:
    train: train.Frames
    test: Recording


def split_session(folder: Path, train_share: float = 0.5) -> Split:
    """First `train_share` of every gesture file trains; the rest of the open (wrist
    extension) and fist files, back to back, is the stream the device sees."""
    sess = load_myo_readings_session(session_folder(folder))
    parts, rest = [], []
    for g in GESTURES:
        rec = sess[g]
        cut = rec.duration_s * train_share
        parts.append(train.frames(slice_time(rec, 0.0, cut)))
        if g != MYO_READINGS_REST:
            rest.append(slice_time(rec, cut, rec.duration_s + 1.0))
    return Split(train=train.stack(parts), test=concat(rest))
