"""The two pipelines the project is measured against, on the same folds and the same
metric code (``host.thresholds`` cycles and folds, ``host.metrics``):

* :class:`LdaPeer` -- what the common EMG toolkits ship: linear discriminant analysis on
  the time-domain features (the firmware's ``td`` extractor), its class decision per
  frame, a majority vote over the last ``votes`` frames as the command. Its window, step
  and vote length are tuned by cross-validation over the training cycles.
* :func:`paper_pipeline` -- the paper's: the 200 ms envelope (8 values per frame), a
  random forest of 50 trees, the 0.5 s median filter and L_O / L_C chosen by
  cross-validation with the pre-issue-10 rule (no sustained-intent flicker, then most
  correct events, then lowest latency; no neighbourhood margin).

Neither needs to fit the device; both are scored offline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.ensemble import RandomForestClassifier

from host import evaluate as ev
from host import labels as lb
from host import metrics
from host import thresholds as th
from host.evaluate import Refused
from host.firmware import use_firmware
from host.session import Session

use_firmware()
from core import featspec  # noqa: E402

VOTES = (5, 9, 15, 25)  # frames (odd: no ties), 100..500 ms at 50 Hz
PAPER_TREES = 50


def majority(pred: np.ndarray, votes: int) -> np.ndarray:
    """Command per frame: the majority of the last ``votes`` class decisions (CLOSE until
    ``votes`` decisions exist, as the device holds CLOSE until its window is full)."""
    if votes < 1 or votes % 2 == 0:
        raise ValueError(f"votes must be a positive odd number, got {votes}")
    p = np.asarray(pred, dtype=np.int64)
    c = np.concatenate([[0], np.cumsum(p)])
    out = np.zeros(p.size, dtype=np.int8)
    if p.size >= votes:
        s = c[votes:] - c[:-votes]
        out[votes - 1:] = (2 * s > votes).astype(np.int8)
    return out


def _points(cmds: Sequence[np.ndarray], held: Sequence[tuple[np.ndarray, np.ndarray]]
            ) -> th.GridPoint:
    events = correct = sus = spur = hits = total = 0
    lat: list[float] = []
    minutes = 0.0
    for cmd, (g, t) in zip(cmds, held, strict=True):
        keep = g != lb.UNLABELLED
        c, gg, tt = cmd[keep], g[keep], t[keep]
        if c.size < 2:
            continue
        rep, sp, su = metrics.judge(c, gg, tt)
        events += rep.n_events
        correct += rep.n_correct
        lat.extend(rep.latencies_s)
        sus += int(su.size)
        spur += int(sp.size)
        minutes += metrics.duration_s(tt) / 60.0
        hits += int(np.sum(c == gg))
        total += int(c.size)
    return th.GridPoint(0, 0, events, correct, sus, float(np.mean(lat)) if lat else None,
                        hits / total if total else 0.0, spur, round(minutes, 4))


def _key(p: th.GridPoint) -> tuple:
    lat = p.mean_latency_s if p.mean_latency_s is not None else float("inf")
    return (p.sustained_spurious, -p.correct, p.spurious, lat, -p.accuracy)


@dataclass
class LdaPeer:
    """LDA + majority vote, tuned on the training cycles (module docstring)."""

    windows: tuple[int, ...] = (16, 24, 40)
    steps: tuple[int, ...] = (4, 8)
    votes: tuple[int, ...] = VOTES
    deadband: int = 2
    folds: int = th.DEFAULT_FOLDS
    spec: dict[str, Any] = field(default_factory=dict)
    vote: int = 0
    model: Any = None
    tried: list[dict[str, Any]] = field(default_factory=list)

    def fit(self, sessions: Sequence[Session]) -> LdaPeer:
        if not self.windows or not self.steps or not self.votes:
            raise Refused("LdaPeer needs windows, steps and votes to choose from")
        best: tuple | None = None
        for w in self.windows:
            for st in self.steps:
                sp = featspec.spec(featspec.TD, w, self.deadband, st)
                streams = [ev.session_frames(s, "auto", sp) for s in sessions]
                th.check_trainable(streams)
                held = self._cv(streams)
                for v in self.votes:
                    pt = _points([majority(p, v) for p, _, _ in held],
                                 [(g, t) for _, g, t in held])
                    self.tried.append({"window": w, "step": st, "votes": v,
                                       **pt.as_dict()})
                    k = (_key(pt), len(self.tried))
                    if best is None or k < best[0]:
                        best = (k, sp, v, streams)
        assert best is not None
        _, self.spec, self.vote, streams = best
        X = np.concatenate([s.X[s.labelled] for s in streams])
        y = np.concatenate([s.labels[s.labelled] for s in streams])
        self.model = LinearDiscriminantAnalysis().fit(X, y)
        return self

    def _cv(self, streams: list[ev.SessionFrames]
            ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        units = [(s, c) for s, fr in enumerate(streams)
                 for c in th.cycles(fr.labels, fr.instruction)]
        k, fold_of = th.assign_folds([c for _, c in units], self.folds)
        out = []
        for f in range(k):
            Xs, ys = [], []
            for s, fr in enumerate(streams):
                m = fr.labelled.copy()
                for u, (s2, c) in enumerate(units):
                    if s2 == s and fold_of[u] == f:
                        m[c.start:c.stop] = False
                Xs.append(fr.X[m])
                ys.append(fr.labels[m])
            model = LinearDiscriminantAnalysis().fit(np.concatenate(Xs), np.concatenate(ys))
            for u, (s, c) in enumerate(units):
                if fold_of[u] == f:
                    fr = streams[s]
                    pred = model.predict(fr.X[c.start:c.stop])
                    out.append((pred, fr.labels[c.start:c.stop], fr.t_s[c.start:c.stop]))
        return out

    def commands(self, session: Session) -> tuple[np.ndarray, ev.SessionFrames]:
        if self.model is None:
            raise RuntimeError("LdaPeer is not fitted")
        fr = ev.session_frames(session, "auto", self.spec)
        return majority(self.model.predict(fr.X), self.vote), fr


def paper_pipeline(sessions: Sequence[Session], seed: int = 0,
                   folds: int = th.DEFAULT_FOLDS) -> th.Trained:
    """The paper's pipeline (module docstring), trained on ``sessions``."""
    sp = featspec.spec(featspec.default_kind(sessions[0].rec.emg_mode))
    streams = [ev.session_frames(s, "auto", sp) for s in sessions]

    def fit(X: np.ndarray, y: np.ndarray) -> Any:
        return RandomForestClassifier(n_estimators=PAPER_TREES, random_state=seed,
                                      n_jobs=1).fit(X, y)
    big = th.Limits(PAPER_TREES, 1 << 10, 1 << 30)
    return th.train(streams, big, seed=seed, folds=folds, margin=0, progress=False, fit=fit)
