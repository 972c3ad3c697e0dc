"""Training data and the forest: frames from recordings through the firmware's own
feature code, labelled in the device's command space, and a seeded random forest."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.ensemble import RandomForestClassifier

from host import evaluate as ev
from host import metrics
from host.datasets import Recording


@dataclass(frozen=True)
class Frames:
    X: np.ndarray  # (n, 8) int: the feature vectors the device computes
    y: np.ndarray  # (n,) 0 CLOSE / 1 OPEN
    t_s: np.ndarray  # time of the sample that completed each frame
    emg_mode: int


def frames(rec: Recording, spec: dict[str, Any] | None = None, cmap: Any = None) -> Frames:
    """The device's 50 Hz feature frames for a recording (``spec``: the feature spec,
    default the paper's; ``cmap``: a donning calibration map), each labelled by the intent
    at the sample that completed it (plain open / relax+close labelling)."""
    X, idx = ev.recording_frames(rec, spec, cmap)
    y = metrics.intent_to_label(rec.intent[idx])
    return Frames(X=X, y=y, t_s=rec.t_s[idx], emg_mode=rec.emg_mode)


def stack(parts: list[Frames]) -> Frames:
    modes = {p.emg_mode for p in parts}
    if len(modes) != 1:
        raise ValueError(f"cannot mix EMG modes {sorted(modes)} in one training set")
    return Frames(
        X=np.concatenate([p.X for p in parts]),
        y=np.concatenate([p.y for p in parts]),
        t_s=np.concatenate([p.t_s for p in parts]),
        emg_mode=modes.pop(),
    )


def train_forest(
    data: Frames, *, n_estimators: int = 10, max_depth: int | None = 8, seed: int = 0
) -> RandomForestClassifier:
    classes = np.unique(data.y)
    if len(classes) != 2:
        raise ValueError(f"training needs both open and close frames, got classes {classes}")
    model = RandomForestClassifier(
        n_estimators=n_estimators, max_depth=max_depth, random_state=seed, n_jobs=1
    )
    return model.fit(data.X, data.y)
