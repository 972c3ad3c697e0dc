"""Choosing L_O and L_C from the training data alone, by cross-validation over its
open/close cycles; and the forest, fitted under the board profile's size limits.

Cycles. Labels are forward-filled over unlabelled frames. Every run of a gesture
instruction -- open, or close where the session has close cues -- is the core of one
cycle, which extends to the middle of the relax stretches on either side (the first cycle
from the start of the stream, the last to its end). An open cycle holds both of its
events, close->open and open->close, with enough close frames before the first for the
median window to fill; a close cycle holds none (relax and close are both C) and tests
that a fist does not open the hand. Without instruction codes (or without close cues) the
cycles are the OPEN runs alone, as before. A training set needs at least two open cycles.

Folds. ``k = min(folds, open cycles)``; open cycles go to folds round robin (cycle ``c``
to ``c % k``, interleaved so slow drift spreads across folds), and so do close cycles,
separately: every fold holds out open and (where there are at least two) close cycles,
and trains on every class -- rest, open and close -- of the others. For each fold a
forest is fitted on the labelled frames of the other folds' cycles and predicts the held
-out cycles; each held-out cycle is run on its own through the firmware's classifier
adapter and median filter, from an empty window, as the device would meet it.

Grid. For every threshold pair the firmware's ``Thresholds.decide`` turns the filtered
stream into commands; per pair, over all held-out cycles: events, correct events (850 ms),
command changes away from the label during sustained intent (>= 850 ms after the last
label change), all spurious changes (the paper's definition, ``host.metrics``), mean
latency of correct events, accuracy. The choice, lexicographically:

1. no spurious change during sustained intent (with ``margin`` > 0: at the pair and at
   every neighbouring pair of the grid, +- ``margin`` steps in L_O and in L_C);
2. most correct events (with a margin: at the worst of those neighbours first);
3. fewest spurious changes; 4. lowest mean latency; 5. highest accuracy;
6. the more conservative pair (higher L_O, then lower L_C: never hold the hand open
   against the user).

A neighbourhood keeps the choice off the edge of the good region (another donning shifts
the forest's probabilities a little, and a pair that only just worked in cross-validation
is the first to flicker there); ``host.training`` gets that robustness from scoring the
held-out cycles as simulated other donnings see them instead, and uses margin 0. When no
pair meets rule 1, ``Choice.warning`` says so and the fallback is documented in the
choice: the pairs with the fewest sustained-intent spurious changes, then rules 2-6.

Pairs with L_O + L_C < 1 are left out of the default grid: there both thresholds fire
together, CLOSE wins, and each is the same rule as a pair with L_O + L_C = 1.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from sklearn.ensemble import RandomForestClassifier
from tqdm import tqdm

from codegen.export import forest_stats
from host import datasets as ds
from host import labels as lb
from host import metrics
from host.evaluate import (
    WINDOW,
    Refused,
    SessionFrames,
    commands_for,
    filtered,
    p_open_permille,
)
from host.firmware import use_firmware

use_firmware()
from core import intent, profiles  # noqa: E402

GRID_STEP = 50
GRID = tuple(range(300, 1000, GRID_STEP))  # permille: 0.30, 0.35, ..., 0.95
DEFAULT_FOLDS = 6
DEFAULT_MARGIN = 0
MIN_CYCLES = 2

Fit = Callable[[np.ndarray, np.ndarray], Any]  # (X, y) -> a fitted model with predict_proba
Perturb = Callable[[np.ndarray, int], np.ndarray]  # (held-out X, k) -> as donning k sees it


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


def fit_forest(X: np.ndarray, y: np.ndarray, limits: Limits, seed: int,
               leaves: int | None = None) -> RandomForestClassifier:
    """A seeded random forest that always fits the limits (and so the device): at most
    ``leaves`` leaves per tree, and never more than the node budget allows. The first n
    trees of it are exactly the forest of n trees with the same seed (scikit-learn draws
    the trees' seeds one after the other), which lets cross-validation score every tree
    count from one fit."""
    classes = np.unique(y)
    if classes.tolist() != [metrics.CLOSE, metrics.OPEN]:
        names = [metrics.LABEL_NAMES.get(int(c), str(c)) for c in classes]
        raise Refused(f"training needs both open and close frames, got only {names}")
    cap = limits.max_leaf_nodes if leaves is None else min(int(leaves), limits.max_leaf_nodes)
    model = RandomForestClassifier(
        n_estimators=limits.trees, max_depth=limits.depth, max_leaf_nodes=max(2, cap),
        random_state=seed, n_jobs=1,
    ).fit(X, y)
    st = forest_stats(model)
    got = Limits(st["n_estimators"], st["max_depth"], st["n_nodes"])
    assert got.within(limits), (got, limits)
    return model


def first_trees(model: RandomForestClassifier, n: int) -> RandomForestClassifier:
    """The forest of the model's first ``n`` trees (the same object scikit-learn fits for
    ``n_estimators=n`` and the same seed)."""
    if not 1 <= n <= len(model.estimators_):
        raise ValueError(f"first_trees: n must be 1..{len(model.estimators_)}, got {n}")
    if n == len(model.estimators_):
        return model
    out = RandomForestClassifier(**{**model.get_params(), "n_estimators": n})
    for attr in ("classes_", "n_classes_", "n_features_in_", "n_outputs_", "estimator_"):
        if hasattr(model, attr):
            setattr(out, attr, getattr(model, attr))
    out.estimators_ = model.estimators_[:n]
    return out


def tree_probabilities(model: RandomForestClassifier, X: np.ndarray) -> np.ndarray:
    """(n frames, trees) P(OPEN) of every tree; the mean of the first n columns is the
    n-tree forest's ``predict_proba`` (same order of summation as scikit-learn's)."""
    k = list(model.classes_).index(metrics.OPEN)
    Xf = np.asarray(X, dtype=np.float32)
    return np.column_stack([t.predict_proba(Xf)[:, k] for t in model.estimators_])


def prefix_proba(per_tree: np.ndarray, n: int) -> np.ndarray:
    """[P(CLOSE), P(OPEN)] of the first n trees, as scikit-learn's predict_proba adds them."""
    acc = np.zeros(per_tree.shape[0])
    for j in range(n):
        acc += per_tree[:, j]
    p1 = acc / n
    return np.column_stack([1.0 - p1, p1])


# ------------------------------------------------------------------------------ cycles


def _ffill(labels: np.ndarray) -> np.ndarray:
    lab = np.asarray(labels)
    known = np.flatnonzero(lab != lb.UNLABELLED)
    if known.size == 0:
        return lab.copy()
    idx = np.searchsorted(known, np.arange(lab.size), side="right") - 1
    return lab[known[np.maximum(idx, 0)]]


@dataclass(frozen=True)
class Cycle:
    """Half-open frame range of one cycle and what its core is ("open" or "close")."""

    start: int
    stop: int
    kind: str


def cycles(labels: np.ndarray, instruction: np.ndarray | None = None) -> list[Cycle]:
    """The open and close cycles of a stream (module docstring)."""
    f = _ffill(labels)
    if f.size == 0 or np.all(f == lb.UNLABELLED):
        return []
    is_open = f == metrics.OPEN
    core = is_open.astype(np.int8)
    if instruction is not None:
        ins = np.asarray(instruction)
        core = np.where(is_open, 1, np.where((ins == ds.CLOSE) & (f == metrics.CLOSE), 2, 0))
    runs: list[tuple[int, int, int]] = []  # (start, stop, core code)
    edges = np.flatnonzero(np.diff(core)) + 1
    bounds = [0, *edges.tolist(), int(core.size)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if core[a]:
            if runs and runs[-1][2] == core[a] and runs[-1][1] == a:
                runs[-1] = (runs[-1][0], b, int(core[a]))
            else:
                runs.append((a, b, int(core[a])))
    if not any(r[2] == 1 for r in runs):
        return []
    cuts = [0] + [(runs[k][1] + runs[k + 1][0]) // 2 for k in range(len(runs) - 1)]
    cuts.append(int(f.size))
    return [Cycle(cuts[k], cuts[k + 1], "open" if runs[k][2] == 1 else "close")
            for k in range(len(runs))]


def cycle_bounds(labels: np.ndarray, instruction: np.ndarray | None = None
                 ) -> list[tuple[int, int]]:
    """Half-open frame ranges of the cycles (module docstring)."""
    return [(c.start, c.stop) for c in cycles(labels, instruction)]


# ---------------------------------------------------------------------- cross-validation


@dataclass
class HeldOut:
    """One held-out cycle: the fold's forest's view of it, filtered by the firmware.
    ``per_tree`` keeps every tree's P(OPEN), so smaller forests can be scored too."""

    stream: int
    start: int
    stop: int
    fold: int
    kind: str
    t_s: np.ndarray
    labels: np.ndarray
    p_open: np.ndarray
    p_open2: np.ndarray
    full: np.ndarray
    per_tree: np.ndarray | None = None
    variant: int = 0  # 0: as recorded; k > 0: the k-th simulated other donning


@dataclass
class CrossValidation:
    cycles: list[HeldOut]
    folds: int
    limits: Limits
    seed: int
    fold_sizes: list[int] = field(default_factory=list)
    trees: int = 0  # trees behind p_open (0: not a forest)
    window: int = WINDOW  # median filter frames behind p_open2

    def commands(self, l_open: int, l_close: int) -> list[np.ndarray]:
        return [commands_for(c.p_open2, c.full, l_open, l_close) for c in self.cycles]

    def with_trees(self, n: int) -> CrossValidation:
        """The same folds scored by the first ``n`` trees of every fold's forest."""
        out = []
        for h in self.cycles:
            if h.per_tree is None:
                raise ValueError("this cross-validation kept no per-tree probabilities")
            p = p_open_permille(prefix_proba(h.per_tree, n), 1)
            p2, full = filtered(p, self.window)
            out.append(replace(h, p_open=p, p_open2=p2, full=full))
        return replace(self, cycles=out, trees=n)

    def with_window(self, window: int) -> CrossValidation:
        """The same held-out probabilities through a median filter of ``window`` frames."""
        if window < 1:
            raise ValueError(f"median window must be >= 1 frame, got {window}")
        out = []
        for h in self.cycles:
            p2, full = filtered(h.p_open, window)
            out.append(replace(h, p_open2=p2, full=full))
        return replace(self, cycles=out, window=window)


def count_cycles(streams: Sequence[SessionFrames]) -> int:
    """Open cycles over all streams (the ones that hold events)."""
    return sum(1 for s in streams for c in cycles(s.labels, s.instruction) if c.kind == "open")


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


def assign_folds(units: Sequence[Cycle], folds: int) -> tuple[int, list[int]]:
    """(k, fold of every cycle): open and close cycles round robin, each on its own."""
    n_open = sum(1 for u in units if u.kind == "open")
    k = min(folds, n_open)
    seen = {"open": 0, "close": 0}
    out = []
    for u in units:
        out.append(seen[u.kind] % k)
        seen[u.kind] += 1
    return k, out


def cross_validate(streams: Sequence[SessionFrames], limits: Limits, seed: int = 0,
                   folds: int = DEFAULT_FOLDS, progress: bool | None = None,
                   fit: Fit | None = None, keep_trees: bool = False,
                   perturb: Perturb | None = None, donnings: int = 0) -> CrossValidation:
    """Fit one model per fold and filter every held-out cycle (module docstring).
    ``fit`` defaults to :func:`fit_forest` under ``limits``; ``keep_trees`` keeps every
    tree's probabilities for :meth:`CrossValidation.with_trees`; with ``perturb``, every
    held-out cycle is also scored as ``donnings`` simulated other donnings see it
    (``HeldOut.variant`` 1..donnings), so the grid rewards thresholds that survive them."""
    if donnings < 0 or (donnings and perturb is None):
        raise ValueError(f"donnings must be >= 0 and come with perturb, got {donnings}")
    check_trainable(streams)
    if folds < 2:
        raise Refused(f"--folds must be at least 2, got {folds}")
    fitter = fit or (lambda X, y: fit_forest(X, y, limits, seed))
    units = [(s, c) for s, fr in enumerate(streams) for c in cycles(fr.labels, fr.instruction)]
    k, fold_of = assign_folds([c for _, c in units], folds)
    member = [np.full(len(fr), -1, dtype=np.int64) for fr in streams]
    for u, (s, c) in enumerate(units):
        member[s][c.start:c.stop] = fold_of[u]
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
            model = fitter(np.concatenate(Xs), y)
        except Refused as e:
            raise Refused(f"cross-validation fold {f + 1}/{k}: {e}") from None
        sizes.append(int(y.size))
        open_index = list(model.classes_).index(metrics.OPEN)
        for u, (s, c) in enumerate(units):
            if fold_of[u] != f:
                continue
            fr = streams[s]
            for v in range(donnings + 1):
                Xh = fr.X[c.start:c.stop]
                if v:
                    assert perturb is not None
                    Xh = perturb(Xh, 1000 * u + v)
                per_tree = None
                if keep_trees and isinstance(model, RandomForestClassifier):
                    per_tree = tree_probabilities(model, Xh)
                    p = p_open_permille(prefix_proba(per_tree, per_tree.shape[1]), 1)
                else:
                    p = p_open_permille(model.predict_proba(Xh), open_index)
                p2, full = filtered(p)
                out.append(HeldOut(s, c.start, c.stop, f, c.kind, fr.t_s[c.start:c.stop],
                                   fr.labels[c.start:c.stop], p, p2, full, per_tree, v))
    out.sort(key=lambda h: (h.variant, h.stream, h.start))
    n_trees = limits.trees if fit is None else 0
    return CrossValidation(cycles=out, folds=k, limits=limits, seed=seed, fold_sizes=sizes,
                           trees=n_trees)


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
    spurious: int = 0  # every spurious change (host.metrics), sustained or not
    minutes: float = 0.0  # of held-out data scored

    def as_dict(self) -> dict[str, Any]:
        return {"l_open": self.l_open / intent.Q, "l_close": self.l_close / intent.Q,
                "events": self.events, "correct": self.correct,
                "sustained_spurious": self.sustained_spurious, "spurious": self.spurious,
                "minutes": self.minutes, "mean_latency_s": self.mean_latency_s,
                "accuracy": self.accuracy}


def score_pair(cv: CrossValidation, l_open: int, l_close: int) -> GridPoint:
    events = correct = sustained = spurious = hits = total = 0
    minutes = 0.0
    lat: list[float] = []
    for h, cmd in zip(cv.cycles, cv.commands(l_open, l_close), strict=True):
        keep = h.labels != lb.UNLABELLED
        c, g, t = cmd[keep], h.labels[keep], h.t_s[keep]
        if c.size < 2:
            continue
        rep, spur, sus = metrics.judge(c, g, t)
        events += rep.n_events
        correct += rep.n_correct
        lat.extend(rep.latencies_s)
        sustained += int(sus.size)
        spurious += int(spur.size)
        minutes += metrics.duration_s(t) / 60.0
        hits += int(np.sum(c == g))
        total += int(c.size)
    return GridPoint(l_open, l_close, events, correct, sustained,
                     float(np.mean(lat)) if lat else None, hits / total if total else 0.0,
                     spurious, round(minutes, 4))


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


@dataclass(frozen=True)
class Choice:
    point: GridPoint
    reason: str
    feasible: int  # pairs without a sustained-intent spurious change
    robust_correct: int = 0  # correct events at the worst neighbour of the chosen pair
    robust_sustained: int = 0  # sustained spurious changes at the worst neighbour
    warning: str | None = None  # set when no pair met the criterion (the fallback was used)

    def key(self) -> tuple:
        """Order of two choices (e.g. of two forests): smaller is better, by the rules of
        the module docstring."""
        p = self.point
        lat = p.mean_latency_s if p.mean_latency_s is not None else float("inf")
        return (self.robust_sustained, p.sustained_spurious, -self.robust_correct,
                -p.correct, p.spurious, lat, -p.accuracy)


def _neighbours(points: Sequence[GridPoint], margin: int, step: int
                ) -> list[list[GridPoint]]:
    by = {(p.l_open, p.l_close): p for p in points}
    out = []
    for p in points:
        nb = [by[(p.l_open + i * step, p.l_close + j * step)]
              for i in range(-margin, margin + 1) for j in range(-margin, margin + 1)
              if (p.l_open + i * step, p.l_close + j * step) in by]
        out.append(nb)
    return out


def choose(points: Sequence[GridPoint], margin: int = DEFAULT_MARGIN,
           step: int = GRID_STEP) -> Choice:
    """The best pair by the rules in the module docstring (``margin`` grid steps of
    neighbourhood, 0 for none)."""
    if not points:
        raise Refused("no threshold pair to choose from")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    nbs = _neighbours(points, margin, step)
    rob_sus = [max(q.sustained_spurious for q in nb) for nb in nbs]
    rob_ok = [min(q.correct for q in nb) for nb in nbs]

    def key(i: int) -> tuple:
        p = points[i]
        lat = p.mean_latency_s if p.mean_latency_s is not None else float("inf")
        return (rob_sus[i], p.sustained_spurious, -rob_ok[i], -p.correct, p.spurious, lat,
                -p.accuracy, -p.l_open, p.l_close)

    feasible = sum(1 for p in points if p.sustained_spurious == 0)
    robust = sum(1 for r in rob_sus if r == 0)
    best = min(range(len(points)), key=key)
    warning = None
    if robust and margin == 0:
        why = (f"{feasible} of {len(points)} pairs had no spurious change during sustained "
               "intent; of those, most correct events, then fewest spurious changes, then "
               "lowest latency")
    elif robust:
        why = (f"{feasible} of {len(points)} pairs had no spurious change during sustained "
               f"intent, {robust} with none at their neighbours either (+-{margin} grid "
               "step); of those, most correct events at the worst neighbour, then at the "
               "pair, then fewest spurious changes, then lowest latency")
    elif feasible:
        why = (f"{feasible} of {len(points)} pairs had no spurious change during sustained "
               "intent, but each has a neighbour that does; chose among those with the "
               "fewest at their neighbours, then as usual")
    else:
        least = min(p.sustained_spurious for p in points)
        why = (f"no pair avoided spurious changes during sustained intent (fallback: among "
               f"the fewest -- {least} at best --, most correct events, then lowest "
               "latency)")
        warning = (f"no threshold pair avoided spurious changes during sustained intent in "
                   f"cross-validation (at best {least}); L_O/L_C are the fallback choice and "
                   "the device may flicker: record a longer session or check the armband")
    return Choice(point=points[best], reason=why, feasible=feasible,
                  robust_correct=rob_ok[best], robust_sustained=rob_sus[best],
                  warning=warning)


# ------------------------------------------------------------------ the whole training


@dataclass
class Trained:
    """A trained model with its thresholds and everything the training report needs."""

    model: Any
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
    spec: dict[str, Any] = field(default_factory=dict)
    reference: list | None = None  # the training donning's calibration means
    donning: dict[str, Any] = field(default_factory=dict)  # how the device calibrates
    search: list[dict[str, Any]] = field(default_factory=list)  # every setting CV tried
    leaves: int | None = None
    median_window_s: float = WINDOW / 50.0

    @property
    def window(self) -> int:
        """Median filter frames at 50 Hz (``core.intent.window_frames``)."""
        return intent.window_frames(self.median_window_s, 50)

    @property
    def open_index(self) -> int:
        return list(self.model.classes_).index(metrics.OPEN)

    def cv_trace(self, stream: int) -> dict[str, np.ndarray]:
        """The held-out cycles of one stream back in time order, at the chosen pair."""
        cyc = [(h, c) for h, c in zip(self.cv.cycles, self.cv.commands(self.l_open,
                                                                       self.l_close),
                                      strict=True) if h.stream == stream and h.variant == 0]
        return {
            "t_s": np.concatenate([h.t_s for h, _ in cyc]),
            "labels": np.concatenate([h.labels for h, _ in cyc]),
            "p_open": np.concatenate([h.p_open for h, _ in cyc]),
            "p_open2": np.concatenate([h.p_open2 for h, _ in cyc]),
            "command": np.concatenate([c for _, c in cyc]),
        }


def thresholds_for(cv: CrossValidation, l_open: int | None = None,
                   l_close: int | None = None, grid: Iterable[int] = GRID,
                   margin: int = DEFAULT_MARGIN, progress: bool | None = None
                   ) -> tuple[list[GridPoint], Choice]:
    for v, name in ((l_open, "L_O"), (l_close, "L_C")):
        if v is not None and not 0 <= v <= intent.Q:
            raise Refused(f"{name} must be within 0..1, got {v / intent.Q}")
    points = search(cv, l_open, l_close, grid, progress)
    return points, choose(points, margin=margin)


def train(streams: Sequence[SessionFrames], limits: Limits, *, seed: int = 0,
          folds: int = DEFAULT_FOLDS, l_open: int | None = None, l_close: int | None = None,
          grid: Iterable[int] = GRID, margin: int = DEFAULT_MARGIN,
          progress: bool | None = None, fit: Fit | None = None) -> Trained:
    """Fixed features and forest: label checks, cross-validation over cycles, the
    threshold grid (or the clinician's values), then the final model on every labelled
    frame. (``host.training`` chooses the features and the forest's size first.)"""
    streams = list(streams)
    cv = cross_validate(streams, limits, seed, folds, progress, fit)
    points, choice = thresholds_for(cv, l_open, l_close, grid, margin, progress)
    X = np.concatenate([s.X[s.labelled] for s in streams])
    y = np.concatenate([s.labels[s.labelled] for s in streams])
    model = (fit or (lambda X_, y_: fit_forest(X_, y_, limits, seed)))(X, y)
    return Trained(
        model=model, streams=streams, cv=cv, points=points, choice=choice,
        l_open=choice.point.l_open, l_close=choice.point.l_close,
        l_open_source="override" if l_open is not None else "cross-validation",
        l_close_source="override" if l_close is not None else "cross-validation",
        limits=limits, seed=seed, spec=dict(streams[0].spec),
    )
