"""Choosing L_O and L_C from the training session alone, by cross-validation over its
open/close cycles; and the forest, fitted under the board profile's size limits.

Cycles. Labels are forward-filled over unlabelled frames; every run of OPEN frames is one
cycle, which extends to the middle of the CLOSE runs on either side (the first cycle from
the start of the stream, the last to its end). So every held-out cycle holds both of its
events, close->open and open->close, with enough close frames before the first for the
median window to fill. A session (or all training sessions together) needs at least two
cycles: with one there is nothing to hold out.

Folds. ``k = min(folds, cycles)``; cycle ``c`` goes to fold ``c % k`` (interleaved, so slow
drift over a session spreads across folds); ``k == cycles`` is leave-one-cycle-out. For
each fold a forest is fitted on the labelled frames of the other folds' cycles and
predicts the held-out cycles; each held-out cycle is run on its own through the
firmware's classifier adapter and median filter, from an empty window, as the device
would meet it.

Grid. For every threshold pair the firmware's ``Thresholds.decide`` turns the filtered
stream into commands; per pair, over all held-out cycles: events, correct events (850 ms),
command changes away from the label during sustained intent (>= 850 ms after the last
label change), mean latency of matched events, accuracy. The choice, lexicographically:

1. no spurious change during sustained intent (if no pair achieves that: the fewest);
2. most correct events;
3. lowest mean latency;
4. highest accuracy;
5. the more conservative pair (higher L_O, then lower L_C: never hold the hand open
   against the user).

Pairs with L_O + L_C < 1 are left out of the default grid: there both thresholds fire
together, CLOSE wins, and each is the same rule as a pair with L_O + L_C = 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sklearn.ensemble import RandomForestClassifier
from tqdm import tqdm

from codegen.export import forest_stats
from host import labels as lb
from host import metrics
from host.evaluate import (
    Refused,
    SessionFrames,
    commands_for,
    filtered,
    p_open_permille,
    sustained_spurious,
)
from host.firmware import use_firmware

use_firmware()
from core import intent, profiles  # noqa: E402

GRID = tuple(range(300, 1000, 50))  # permille: 0.30, 0.35, ..., 0.95
DEFAULT_FOLDS = 6
MIN_CYCLES = 2




def _disable(progress: bool | None) -> bool | None:
    """tqdm's ``disable``: None shows bars only on a terminal."""
    return None if progress is None else not progress


# ------------------------------------------------------------------------------ forest


@dataclass(frozen=True)
class Limits:
    """Forest size limits: trees, depth per tree, nodes over the whole forest."""

    trees: int
    depth: int
    nodes: int

    @classmethod
    def for_profile(cls, profile: str) -> Limits:
        try:
            f = profiles.PROFILES[profile]["forest"]
        except KeyError:
            raise Refused(f"unknown board profile {profile!r} "
                          f"(known: {', '.join(profiles.PROFILES)})") from None
        return cls(int(f["trees"]), int(f["depth"]), int(f["nodes"]))

    @property
    def max_leaf_nodes(self) -> int:
        """Leaves per tree so that trees x (2 leaves - 1) <= nodes."""
        return max(2, (self.nodes // self.trees + 1) // 2)

    def within(self, other: Limits) -> bool:
        return (self.trees <= other.trees and self.depth <= other.depth
                and self.nodes <= other.nodes)

    def as_dict(self) -> dict[str, int]:
        return {"trees": self.trees, "depth": self.depth, "nodes": self.nodes}


def fit_forest(X: np.ndarray, y: np.ndarray, limits: Limits, seed: int) -> RandomForestClassifier:
    """A seeded random forest that always fits the limits (and so the device)."""
    classes = np.unique(y)
    if classes.tolist() != [metrics.CLOSE, metrics.OPEN]:
        names = [metrics.LABEL_NAMES.get(int(c), str(c)) for c in classes]
        raise Refused(f"training needs both open and close frames, got only {names}")
    model = RandomForestClassifier(
        n_estimators=limits.trees, max_depth=limits.depth,
        max_leaf_nodes=limits.max_leaf_nodes, random_state=seed, n_jobs=1,
    ).fit(X, y)
    st = forest_stats(model)
    got = Limits(st["n_estimators"], st["max_depth"], st["n_nodes"])
    assert got.within(limits), (got, limits)
    return model


# ------------------------------------------------------------------------------ cycles


def _ffill(labels: np.ndarray) -> np.ndarray:
    lab = np.asarray(labels)
    known = np.flatnonzero(lab != lb.UNLABELLED)
    if known.size == 0:
        return lab.copy()
    idx = np.searchsorted(known, np.arange(lab.size), side="right") - 1
    return lab[known[np.maximum(idx, 0)]]


def cycle_bounds(labels: np.ndarray) -> list[tuple[int, int]]:
    """Half-open frame ranges of the open/close cycles (module docstring)."""
    f = _ffill(labels)
    if f.size == 0 or np.all(f == lb.UNLABELLED):
        return []
    is_open = (f == metrics.OPEN).astype(np.int8)
    edges = np.diff(np.concatenate([[0], is_open, [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)  # exclusive
    if starts.size == 0:
        return []
    cuts = [0] + [int((ends[k] + starts[k + 1]) // 2) for k in range(starts.size - 1)]
    cuts.append(int(f.size))
    return list(zip(cuts[:-1], cuts[1:], strict=True))


# ---------------------------------------------------------------------- cross-validation


@dataclass
class HeldOut:
    """One held-out cycle: the fold's forest's view of it, filtered by the firmware."""

    stream: int
    start: int
    stop: int
    fold: int
    t_s: np.ndarray
    labels: np.ndarray
    p_open: np.ndarray
    p_open2: np.ndarray
    full: np.ndarray


@dataclass
class CrossValidation:
    cycles: list[HeldOut]
    folds: int
    limits: Limits
    seed: int
    fold_sizes: list[int] = field(default_factory=list)

    def commands(self, l_open: int, l_close: int) -> list[np.ndarray]:
        return [commands_for(c.p_open2, c.full, l_open, l_close) for c in self.cycles]


def count_cycles(streams: Sequence[SessionFrames]) -> int:
    return sum(len(cycle_bounds(s.labels)) for s in streams)


def check_trainable(streams: Sequence[SessionFrames]) -> None:
    """Refuse, with the reason, a training set that has a single class or too few cycles
    for cross-validation."""
    if not streams:
        raise Refused("no training session given")
    labs = np.concatenate([s.labels for s in streams])
    present = sorted({int(v) for v in np.unique(labs)} - {lb.UNLABELLED})
    if present != [metrics.CLOSE, metrics.OPEN]:
        names = [metrics.LABEL_NAMES[c] for c in present] or ["none (all unlabelled)"]
        raise Refused(f"the training session has a single class: only {', '.join(names)} "
                      "frames; the protocol must ask for both open and relax/close")
    n = count_cycles(streams)
    if n < MIN_CYCLES:
        raise Refused(f"the training session has {n} open/close cycle"
                      f"{'' if n == 1 else 's'}; choosing thresholds by cross-validation needs "
                      f"at least {MIN_CYCLES} (record the protocol twice)")


def cross_validate(streams: Sequence[SessionFrames], limits: Limits, seed: int = 0,
                   folds: int = DEFAULT_FOLDS, progress: bool | None = None) -> CrossValidation:
    """Fit one forest per fold and filter every held-out cycle (module docstring)."""
    check_trainable(streams)
    if folds < 2:
        raise Refused(f"--folds must be at least 2, got {folds}")
    bounds = [(s, a, b) for s, fr in enumerate(streams) for a, b in cycle_bounds(fr.labels)]
    k = min(folds, len(bounds))
    fold_of = [c % k for c in range(len(bounds))]
    member = [np.full(len(fr), -1, dtype=np.int64) for fr in streams]
    for c, (s, a, b) in enumerate(bounds):
        member[s][a:b] = fold_of[c]
    out: list[HeldOut] = []
    sizes: list[int] = []
    for f in tqdm(range(k), desc="cross-validation", unit="fold", leave=False,
                  disable=_disable(progress)):
        Xs, ys = [], []
        for s, fr in enumerate(streams):
            m = (member[s] != f) & fr.labelled
            Xs.append(fr.X[m])
            ys.append(fr.labels[m])
        y = np.concatenate(ys)
        try:
            model = fit_forest(np.concatenate(Xs), y, limits, seed)
        except Refused as e:
            raise Refused(f"cross-validation fold {f + 1}/{k}: {e}") from None
        sizes.append(int(y.size))
        open_index = list(model.classes_).index(metrics.OPEN)
        for c, (s, a, b) in enumerate(bounds):
            if fold_of[c] != f:
                continue
            fr = streams[s]
            p = p_open_permille(model.predict_proba(fr.X[a:b]), open_index)
            p2, full = filtered(p)
            out.append(HeldOut(s, a, b, f, fr.t_s[a:b], fr.labels[a:b], p, p2, full))
    out.sort(key=lambda h: (h.stream, h.start))
    return CrossValidation(cycles=out, folds=k, limits=limits, seed=seed, fold_sizes=sizes)


# ------------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class GridPoint:
    l_open: int
    l_close: int
    events: int
    correct: int
    sustained_spurious: int
    mean_latency_s: float | None
    accuracy: float

    def as_dict(self) -> dict[str, Any]:
        return {"l_open": self.l_open / intent.Q, "l_close": self.l_close / intent.Q,
                "events": self.events, "correct": self.correct,
                "sustained_spurious": self.sustained_spurious,
                "mean_latency_s": self.mean_latency_s, "accuracy": self.accuracy}


def score_pair(cv: CrossValidation, l_open: int, l_close: int) -> GridPoint:
    events = correct = spurious = hits = total = 0
    lat: list[float] = []
    for h, cmd in zip(cv.cycles, cv.commands(l_open, l_close), strict=True):
        keep = h.labels != lb.UNLABELLED
        c, g, t = cmd[keep], h.labels[keep], h.t_s[keep]
        if c.size < 2:
            continue
        rep = metrics.correct_events(c, g, t)
        events += rep.n_events
        correct += rep.n_correct
        lat.extend(rep.latencies_s)
        spurious += int(sustained_spurious(c, g, t).size)
        hits += int(np.sum(c == g))
        total += int(c.size)
    return GridPoint(l_open, l_close, events, correct, spurious,
                     float(np.mean(lat)) if lat else None, hits / total if total else 0.0)


def pairs(l_open: int | None = None, l_close: int | None = None,
          grid: Iterable[int] = GRID) -> list[tuple[int, int]]:
    """The candidate pairs: the grid, with either value pinned by a clinician override."""
    g = list(grid)
    los = [l_open] if l_open is not None else g
    lcs = [l_close] if l_close is not None else g
    out = [(a, b) for a in los for b in lcs
           if a + b >= intent.Q or l_open is not None or l_close is not None]
    return out or [(a, b) for a in los for b in lcs]


def search(cv: CrossValidation, l_open: int | None = None, l_close: int | None = None,
           grid: Iterable[int] = GRID, progress: bool | None = None) -> list[GridPoint]:
    cand = pairs(l_open, l_close, grid)
    return [score_pair(cv, a, b) for a, b in tqdm(
        cand, desc="threshold grid", unit="pair", leave=False, disable=_disable(progress))]


def _key(p: GridPoint) -> tuple:
    lat = p.mean_latency_s if p.mean_latency_s is not None else float("inf")
    return (-p.correct, lat, -p.accuracy, -p.l_open, p.l_close)


@dataclass(frozen=True)
class Choice:
    point: GridPoint
    reason: str
    feasible: int  # pairs without a sustained-intent spurious change


def choose(points: Sequence[GridPoint]) -> Choice:
    """The best pair by the rules in the module docstring."""
    if not points:
        raise Refused("no threshold pair to choose from")
    feasible = [p for p in points if p.sustained_spurious == 0]
    if feasible:
        pool = feasible
        why = (f"{len(feasible)} of {len(points)} pairs had no spurious change during "
               "sustained intent; of those, most correct events, then lowest latency")
    else:
        least = min(p.sustained_spurious for p in points)
        pool = [p for p in points if p.sustained_spurious == least]
        why = (f"no pair avoided spurious changes during sustained intent; chose among the "
               f"{len(pool)} with the fewest ({least}), most correct events, then lowest "
               "latency")
    best = min(pool, key=_key)
    return Choice(point=best, reason=why, feasible=len(feasible))


# ------------------------------------------------------------------ the whole training


@dataclass
class Trained:
    """A trained model with its thresholds and everything the training report needs."""

    model: RandomForestClassifier
    streams: list[SessionFrames]
    cv: CrossValidation
    points: list[GridPoint]
    choice: Choice
    l_open: int
    l_close: int
    l_open_source: str
    l_close_source: str
    limits: Limits
    seed: int

    @property
    def open_index(self) -> int:
        return list(self.model.classes_).index(metrics.OPEN)

    def cv_trace(self, stream: int) -> dict[str, np.ndarray]:
        """The held-out cycles of one stream back in time order, at the chosen pair."""
        cyc = [(h, c) for h, c in zip(self.cv.cycles, self.cv.commands(self.l_open,
                                                                       self.l_close),
                                      strict=True) if h.stream == stream]
        return {
            "t_s": np.concatenate([h.t_s for h, _ in cyc]),
            "labels": np.concatenate([h.labels for h, _ in cyc]),
            "p_open": np.concatenate([h.p_open for h, _ in cyc]),
            "p_open2": np.concatenate([h.p_open2 for h, _ in cyc]),
            "command": np.concatenate([c for _, c in cyc]),
        }


def train(streams: Sequence[SessionFrames], limits: Limits, *, seed: int = 0,
          folds: int = DEFAULT_FOLDS, l_open: int | None = None, l_close: int | None = None,
          grid: Iterable[int] = GRID, progress: bool | None = None) -> Trained:
    """Label checks, cross-validation over cycles, the threshold grid (or the clinician's
    values), then the final forest on every labelled frame."""
    for v, name in ((l_open, "L_O"), (l_close, "L_C")):
        if v is not None and not 0 <= v <= intent.Q:
            raise Refused(f"{name} must be within 0..1, got {v / intent.Q}")
    streams = list(streams)
    cv = cross_validate(streams, limits, seed, folds, progress)
    points = search(cv, l_open, l_close, grid, progress)
    choice = choose(points)
    X = np.concatenate([s.X[s.labelled] for s in streams])
    y = np.concatenate([s.labels[s.labelled] for s in streams])
    model = fit_forest(X, y, limits, seed)
    return Trained(
        model=model, streams=streams, cv=cv, points=points, choice=choice,
        l_open=choice.point.l_open, l_close=choice.point.l_close,
        l_open_source="override" if l_open is not None else "cross-validation",
        l_close_source="override" if l_close is not None else "cross-validation",
        limits=limits, seed=seed,
    )
