"""Training that chooses its own settings: the features (kind, window, step), the forest's
size (trees, leaves per tree, within the board profile's budget) and L_O / L_C, all by
cross-validation over the training sessions' cycles (``host.thresholds``), never by
looking at test data. Plus the donning reference the package carries so the device can
calibrate a new donning against it (``core.donning``).

A new donning is the normal case (the armband comes off between sessions), and the
training session has only one. So the forest also learns from simulated re-donnings of
the training frames (``augment`` copies, :func:`redonned`: the 8 electrodes of every
feature block rotated by a fraction of an electrode, the amplitude features scaled by
per-electrode gains -- what the device's calibration leaves uncorrected), and the
threshold grid scores every held-out cycle both as recorded and as ``donnings``
simulated other donnings see it, so the thresholds chosen are ones that survive them.

Search (coordinate-wise, to stay within minutes on the clinic's laptop), every setting
cross-validated as the device will meet it (re-donnings in the fits and among the
held-out cycles) and scored by its threshold grid's best pair (``thresholds.choose``,
ordered by ``Choice.key``: no sustained-intent flicker, most correct events, fewest
spurious changes, lowest latency, accuracy; ties to the cheaper setting):

1. features: every candidate spec (``Options.specs``) with a base forest (``base_trees``
   trees, ``base_leaves`` leaves each), on a coarse threshold grid;
2. forest: for the chosen spec, every leaves-per-tree value with the largest tree count
   the node budget allows, fitted once per fold; every smaller tree count of
   ``Options.trees`` is scored from the same fit (the first n trees of a seeded forest
   are the n-tree forest);
3. filter: the chosen spec and forest through every median filter length of
   ``median_windows_s``, on the full threshold grid.

The final forest is fitted (with the re-donnings) on every labelled frame with the
chosen setting; the thresholds and the median filter are the last stage's choice (or the
clinician's overrides).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from host import donning as dn
from host import evaluate as ev
from host import thresholds as th
from host.evaluate import Refused
from host.firmware import use_firmware
from host.session import Session

use_firmware()
from core import featspec, features, intent  # noqa: E402

RAW_WINDOWS = (16, 24, 40)  # raw samples: 80, 120, 200 ms
RAW_STEPS = (4, 8)  # raw samples between refreshed vectors (20 ms, 40 ms)
FRAME_WINDOWS = (3, 5, 10)  # mode 0x01 frames: 60, 100, 200 ms
TREES = (8, 16, 32, 64)
LEAVES = (32, 64, 128, 256)
MEDIAN_WINDOWS_S = (0.3, 0.4, 0.5)  # the paper's 0.5 s and two shorter ones
COARSE_GRID = tuple(range(300, 1000, 100))  # thresholds while features and forest are chosen


@dataclass(frozen=True)
class Options:
    """What cross-validation may choose from, scikit-learn style: every parameter named,
    checked once in :meth:`validate` (errors name the parameter and the value).

    kinds: feature kinds (``core.features``) per EMG mode, tried in order; windows and
    steps: the raw-sample (0x03) or frame (0x01) windows and the refresh steps; deadband:
    the ZC/SSC deadband of ``td`` (raw units); trees, leaves: forest sizes; base_trees,
    base_leaves: the forest the feature search uses; folds, margin: as in
    ``host.thresholds``; median_windows_s: median filter lengths; gains, rotate: what the
    device's donning calibration corrects (gains "none" by default: per-channel or global
    gains from one short calibration cost events on the shipped recordings, see
    ``host.evidence``'s ablation); augment, donnings: simulated re-donnings (module
    docstring)."""

    raw_kinds: tuple[str, ...] = (featspec.TD,)
    frame_kinds: tuple[str, ...] = (featspec.FRAME_TD,)
    raw_windows: tuple[int, ...] = RAW_WINDOWS
    raw_steps: tuple[int, ...] = RAW_STEPS
    frame_windows: tuple[int, ...] = FRAME_WINDOWS
    deadband: int = 2
    trees: tuple[int, ...] = TREES
    leaves: tuple[int, ...] = LEAVES
    base_trees: int = 16
    base_leaves: int = 128
    folds: int = th.DEFAULT_FOLDS
    margin: int = th.DEFAULT_MARGIN
    seed: int = 0
    median_windows_s: tuple[float, ...] = MEDIAN_WINDOWS_S
    gains: str = "none"
    rotate: bool = True
    augment: int = 4
    donnings: int = 4

    def validate(self) -> Options:
        for name in ("raw_kinds", "frame_kinds"):
            kinds = getattr(self, name)
            want = featspec.EMG_RAW if name == "raw_kinds" else featspec.EMG_FILTERED
            if not kinds or any(featspec.MODE_OF.get(k) != want for k in kinds):
                raise Refused(f"{name} must be non-empty kinds of EMG mode {want:#04x}, "
                              f"got {kinds!r}")
        for name, lo, hi in (("raw_windows", features.DECIMATION, features.MAX_WINDOW),
                             ("raw_steps", features.DECIMATION, features.MAX_STEP),
                             ("frame_windows", 2, features.MAX_FRAME_WINDOW),
                             ("trees", 1, 1023), ("leaves", 2, 1 << 15)):
            v = getattr(self, name)
            if not v or any(not isinstance(x, int) or not lo <= x <= hi for x in v):
                raise Refused(f"{name} must be integers in {lo}..{hi}, got {v!r}")
        if any(s % features.DECIMATION for s in self.raw_steps):
            raise Refused(f"raw_steps must be multiples of {features.DECIMATION}, got "
                          f"{self.raw_steps!r}")
        if not 0 <= self.deadband <= features.MAX_DEADBAND:
            raise Refused(f"deadband must be 0..{features.MAX_DEADBAND}, got {self.deadband}")
        if self.base_trees < 1 or self.base_leaves < 2:
            raise Refused(f"base forest must have >= 1 tree and >= 2 leaves, got "
                          f"{self.base_trees}, {self.base_leaves}")
        if self.folds < 2:
            raise Refused(f"folds must be at least 2, got {self.folds}")
        if self.margin < 0:
            raise Refused(f"margin must be >= 0, got {self.margin}")
        if not self.median_windows_s or any(
                not isinstance(w, (int, float)) or not 0 < w <= 10
                for w in self.median_windows_s):
            raise Refused(f"median_windows_s must be seconds in (0, 10], got "
                          f"{self.median_windows_s!r}")
        if self.augment < 0 or self.donnings < 0:
            raise Refused(f"augment and donnings must be >= 0, got {self.augment}, "
                          f"{self.donnings}")
        if self.gains not in dn.GAIN_MODES:
            raise Refused(f"gains must be one of {dn.GAIN_MODES}, got {self.gains!r}")
        return self

    def specs(self, emg_mode: int) -> list[dict[str, Any]]:
        """Every candidate feature spec for an EMG mode, in trial order."""
        out = []
        if emg_mode == featspec.EMG_RAW:
            for kind in self.raw_kinds:
                for w in self.raw_windows:
                    for st in self.raw_steps:
                        out.append(featspec.spec(kind, w, self.deadband, st))
        else:
            for kind in self.frame_kinds:
                for w in (self.frame_windows if kind == featspec.FRAME_TD else (1,)):
                    out.append(featspec.spec(kind, w))
        return out


@dataclass
class Setting:
    """One candidate cross-validation scored: spec, forest, its grid's choice."""

    spec: dict[str, Any]
    trees: int
    leaves: int
    stage: str
    choice: th.Choice
    points: list[th.GridPoint]
    cv: th.CrossValidation
    order: int = 0
    streams: list[ev.SessionFrames] = field(default_factory=list)
    median_window_s: float = 0.5

    def rank(self) -> tuple:
        return (*self.choice.key(), self.trees * (2 * self.leaves - 1),
                -self.median_window_s, self.order)

    def as_dict(self) -> dict[str, Any]:
        p = self.choice.point
        return {"stage": self.stage, "kind": self.spec.get("kind"),
                "window": self.spec.get("window"), "step": self.spec.get("step"),
                "trees": self.trees, "leaves": self.leaves,
                "median_window_s": self.median_window_s, "l_open": p.l_open / intent.Q,
                "l_close": p.l_close / intent.Q,
                "events": p.events, "correct": p.correct,
                "robust_correct": self.choice.robust_correct,
                "sustained_spurious": p.sustained_spurious, "spurious": p.spurious,
                "minutes": p.minutes, "mean_latency_s": p.mean_latency_s,
                "accuracy": p.accuracy}


def _limits_for(limits: th.Limits, trees: int, leaves: int) -> th.Limits | None:
    """The limits a forest of ``trees`` x ``leaves`` needs, or None past the budget."""
    nodes = trees * (2 * leaves - 1)
    if trees > limits.trees or nodes > limits.nodes:
        return None
    return th.Limits(trees, limits.depth, limits.nodes)


def _fit(X: np.ndarray, y: np.ndarray, spec: dict[str, Any], limits: th.Limits, leaves: int,
         opts: Options) -> Any:
    Xa = redonned(X, spec, opts.augment, opts.seed)
    ya = np.tile(y, opts.augment + 1) if opts.augment > 0 else y
    return th.fit_forest(Xa, ya, limits, opts.seed, leaves=leaves)


def _score(streams: list[ev.SessionFrames], limits: th.Limits, leaves: int, opts: Options,
           keep_trees: bool, robust: bool = True) -> th.CrossValidation:
    """Cross-validation of one setting, as the device will meet it: with the simulated
    re-donnings in the fits and among the held-out cycles (``robust=False``: plain)."""
    spec = streams[0].spec
    plain = Options(**{**opts.__dict__, "augment": 0})

    def fit(X: np.ndarray, y: np.ndarray) -> Any:
        return _fit(X, y, spec, limits, leaves, opts if robust else plain)

    def perturb(X: np.ndarray, k: int) -> np.ndarray:
        return redonned(X, spec, 1, opts.seed + 7919 * k)[len(X):]
    return th.cross_validate(streams, limits, opts.seed, opts.folds, False, fit,
                             keep_trees=keep_trees, perturb=perturb,
                             donnings=opts.donnings if robust else 0)


def _choose(cv: th.CrossValidation, opts: Options, l_open: int | None,
            l_close: int | None, grid: Sequence[int] = th.GRID
            ) -> tuple[list[th.GridPoint], th.Choice]:
    step = grid[1] - grid[0] if len(grid) > 1 else th.GRID_STEP
    for v, name in ((l_open, "L_O"), (l_close, "L_C")):
        if v is not None and not 0 <= v <= intent.Q:
            raise Refused(f"{name} must be within 0..1, got {v / intent.Q}")
    points = th.search(cv, l_open, l_close, grid, False)
    return points, th.choose(points, margin=opts.margin, step=step)


def train(sessions: Sequence[Session], limits: th.Limits, options: Options | None = None, *,
          scheme: str = "auto", l_open: int | None = None, l_close: int | None = None,
          progress: bool | None = None) -> th.Trained:
    """Features, forest and thresholds by cross-validation (module docstring)."""
    opts = (options or Options()).validate()
    sessions = list(sessions)
    if not sessions:
        raise Refused("no training session given")
    modes = {s.rec.emg_mode for s in sessions}
    if len(modes) != 1:
        raise Refused(f"cannot train on a mix of EMG modes {sorted(modes)}")
    mode = modes.pop()
    base = _limits_for(limits, min(opts.base_trees, limits.trees),
                       min(opts.base_leaves, limits.max_leaf_nodes))
    if base is None:  # a tiny profile: the base forest is the profile's own
        base = limits
    base_leaves = min(opts.base_leaves, base.max_leaf_nodes)
    specs = opts.specs(mode)
    tried: list[Setting] = []
    bar = tqdm(total=len(specs) + len(opts.leaves), desc="choosing settings", unit="setting",
               leave=False, disable=th._disable(progress))
    for k, sp in enumerate(specs):
        streams = [ev.session_frames(s, scheme, sp) for s in sessions]
        th.check_trainable(streams)
        cv = _score(streams, base, base_leaves, opts, False, True)
        points, choice = _choose(cv, opts, l_open, l_close, COARSE_GRID)
        tried.append(Setting(sp, base.trees, base_leaves, "features", choice, points, cv, k,
                             streams))
        bar.update(1)
    best_spec = min(tried, key=Setting.rank)
    streams = best_spec.streams
    order = len(tried)
    for leaves in opts.leaves:
        fits = [n for n in opts.trees if _limits_for(limits, n, leaves) is not None]
        bar.update(1)
        if not fits:
            continue
        lim = _limits_for(limits, max(fits), leaves)
        assert lim is not None
        cv = _score(streams, lim, leaves, opts, True, True)
        for n in sorted(fits):
            cvn = cv.with_trees(n)
            points, choice = _choose(cvn, opts, l_open, l_close, COARSE_GRID)
            order += 1
            tried.append(Setting(best_spec.spec, n, leaves, "forest", choice, points, cvn,
                                 order, streams))
    best_forest = min(tried, key=Setting.rank)
    filters: list[Setting] = []
    for w_s in opts.median_windows_s:  # the median filter, on the full threshold grid
        cvw = best_forest.cv.with_window(intent.window_frames(w_s, features.FRAME_HZ))
        points, choice = _choose(cvw, opts, l_open, l_close)
        order += 1
        filters.append(Setting(best_forest.spec, best_forest.trees, best_forest.leaves,
                               "filter", choice, points, cvw, order, streams, w_s))
    bar.close()
    tried += filters
    best = min(filters, key=Setting.rank)
    final_limits = _limits_for(limits, best.trees, best.leaves) or base
    X = np.concatenate([s.X[s.labelled] for s in streams])
    y = np.concatenate([s.labels[s.labelled] for s in streams])
    model = _fit(X, y, best.spec, final_limits, best.leaves, opts)
    for s in tried:  # the report keeps the figures, not every fold's probabilities
        for h in s.cv.cycles:
            h.per_tree = None
    return th.Trained(
        model=model, streams=streams, cv=best.cv, points=best.points, choice=best.choice,
        l_open=best.choice.point.l_open, l_close=best.choice.point.l_close,
        l_open_source="override" if l_open is not None else "cross-validation",
        l_close_source="override" if l_close is not None else "cross-validation",
        limits=final_limits, seed=opts.seed, spec=dict(best.spec),
        reference=dn.means(sessions),
        donning={"gains": opts.gains, "rotate": opts.rotate},
        search=[s.as_dict() for s in tried], leaves=best.leaves,
        median_window_s=best.median_window_s,
    )


# ----------------------------------------------------------------------- augmentation

AMPLITUDE_BLOCKS = {"mav", "wl", "value", "sum"}  # scale with an electrode's gain


def redonned(X: np.ndarray, spec: dict[str, Any], copies: int, seed: int,
             rotation: float = 0.5, gain_sd: float = 0.25) -> np.ndarray:
    """``copies`` simulated re-donnings of the feature rows, stacked after the originals:
    each copy rotates every block of 8 channels by a fraction of an electrode (uniform in
    +-``rotation``; linear between neighbours, as an electrode between two muscle bellies
    sees part of each) and scales the amplitude blocks by per-electrode gains (log-normal,
    sd ``gain_sd``), rounded back to integers (what the device computes is integer)."""
    if copies <= 0:
        return X
    rng = np.random.default_rng(seed)
    blocks = featspec.BLOCKS[spec.get("kind", featspec.ENVELOPE)]
    out = [X]
    Xf = X.astype(np.float64)
    for _ in range(copies):
        r = rng.uniform(-rotation, rotation)
        k = int(np.floor(r))
        f = r - k
        g = np.exp(rng.normal(0.0, gain_sd, features.CHANNELS))
        A = np.empty_like(Xf)
        for b, name in enumerate(blocks):
            B = Xf[:, 8 * b:8 * b + 8]
            R = (1 - f) * np.roll(B, -k, axis=1) + f * np.roll(B, -(k + 1), axis=1)
            A[:, 8 * b:8 * b + 8] = R * g if name in AMPLITUDE_BLOCKS else R
        out.append(np.rint(A).astype(X.dtype))
    return np.concatenate(out)
