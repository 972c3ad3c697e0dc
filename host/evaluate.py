"""Offline evaluation on the firmware's own code: features (``core.features``), classifier
adapter, median filter and thresholds (``core.intent.Intent``), imported, never
re-implemented. A HIL run of the same stream issues the same commands frame for frame
(``tests/test_evaluate.py``).

Scoring follows ``shared/DESIGN.md`` (accuracy, correct events within 850 ms) through
:mod:`host.metrics`, on the labelled frames only: frames that Table I leaves unlabelled
are run through the filter like every other frame (the device sees them) but are left
out of every score.
"""

from __future__ import annotations

import functools
import sys
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from host import labels as lb
from host import metrics
from host import package as hpackage
from host.datasets import Recording
from host.firmware import use_firmware
from host.session import Session

use_firmware()
from core import config, featspec, features, intent  # noqa: E402

FRAME_HZ = 50
WINDOW = intent.window_frames(config.DEFAULTS["median_window_s"], FRAME_HZ)  # 25 frames
Score = Callable[[list], Sequence[float]]


class Refused(ValueError):
    """The input is well formed but cannot be used as asked (the message says why)."""


@dataclass(frozen=True)
class SessionFrames:
    """A session's 50 Hz feature frames as the device computes them.

    ``index[k]`` is the sample that completed frame ``k``; its instruction and device
    state give the frame's label (``UNLABELLED`` where Table I has no entry). ``spec`` is
    the feature spec (``core.featspec.spec``) and ``cmap`` the donning calibration the
    samples went through first (None: as recorded)."""

    X: np.ndarray  # (n, n_features) int64
    index: np.ndarray  # (n,) int
    t_s: np.ndarray  # (n,) time of the completing sample
    labels: np.ndarray  # (n,) int8: 1 OPEN, 0 CLOSE, -1 unlabelled
    scheme: str  # "table1" or "plain"
    name: str
    instruction: np.ndarray | None = None  # (n,) relax / open / close at each frame
    spec: dict[str, Any] = field(default_factory=dict)
    cmap: Any = None

    def __len__(self) -> int:
        return int(self.X.shape[0])

    @property
    def labelled(self) -> np.ndarray:
        return self.labels != lb.UNLABELLED


def default_spec(emg_mode: int) -> dict[str, Any]:
    """The paper's feature for an EMG mode: the 200 ms envelope (0x03), the values (0x01)."""
    return featspec.spec(featspec.default_kind(emg_mode))


def extractor(spec: dict[str, Any], emg_mode: int) -> Any:
    """The firmware's extractor for ``spec``; Refused if the device could not run it."""
    try:
        return featspec.from_spec(spec, emg_mode)
    except ValueError as e:
        raise Refused(f"feature spec {spec}: {e}") from None


def recording_frames(rec: Recording, spec: dict[str, Any] | None = None,
                     cmap: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """(X, index): the firmware's feature vectors for a recording and, for each, the
    sample that completed it, exactly as the device computes them: every sample through
    the donning calibration ``cmap`` (``core.donning.ChannelMap``) if given, then the
    extractor ``spec`` asks for (default: the paper's feature of the recording's mode)."""
    sp = default_spec(rec.emg_mode) if spec is None else spec
    ex = extractor(sp, rec.emg_mode)
    rows = rec.emg.tolist()
    if cmap is not None and not cmap.identity:
        rows = [list(cmap.apply(r)) for r in rows]
    out, last = features.run(ex, rows)
    X = np.asarray(out, dtype=np.int64).reshape(-1, ex.n_features)
    return X, np.asarray(last, dtype=np.int64)


def session_frames(session: Session, scheme: str = "auto", spec: dict[str, Any] | None = None,
                   cmap: Any = None) -> SessionFrames:
    sp = default_spec(session.rec.emg_mode) if spec is None else spec
    X, idx = recording_frames(session.rec, sp, cmap)
    dev = session.device if session.has_device else None
    try:
        labs, used = lb.label(session.instruction, dev, scheme)
    except ValueError as e:
        raise Refused(f"{session.rec.source}: {e}") from None
    return SessionFrames(X=X, index=idx, t_s=session.rec.t_s[idx], labels=labs[idx],
                         scheme=used, name=session.name,
                         instruction=session.instruction[idx].astype(np.int8), spec=dict(sp),
                         cmap=cmap)


# ------------------------------------------------------------------- firmware intent


@dataclass(frozen=True)
class OfflineRun:
    """Per frame, what the device's Intent holds after the frame: the classifier's
    p_open (permille), twice the filtered p_open (``p_open2``) and the command."""

    p_open: np.ndarray
    p_open2: np.ndarray
    command: np.ndarray


def run_intent(score: Score, open_index: int, X: np.ndarray, l_open: int, l_close: int,
               window: int = WINDOW, progress: bool | None = False) -> OfflineRun:
    """The frames through ``core.intent.Intent`` (classifier adapter, median filter,
    thresholds), exactly as the firmware steps it. ``progress``: None shows a bar on a
    terminal for long streams."""
    it = intent.Intent(intent.Classifier(score, open_index), window, l_open, l_close)
    n = len(X)
    p = np.empty(n, dtype=np.int64)
    p2 = np.empty(n, dtype=np.int64)
    cmd = np.empty(n, dtype=np.int8)
    chunk = 2000
    with tqdm(total=n, desc="offline intent", unit="frame", leave=False,
              disable=True if progress is False or n < 10 * chunk else None) as bar:
        for k, row in enumerate(X.tolist()):
            cmd[k] = it.step(row)
            p[k] = it.p_open
            p2[k] = it.p_open2
            if k % chunk == chunk - 1:
                bar.update(chunk)
    return OfflineRun(p_open=p, p_open2=p2, command=cmd)


def _passthrough(row: list) -> list:
    return row


def run_intent_proba(proba: np.ndarray, open_index: int, l_open: int, l_close: int,
                     window: int = WINDOW) -> OfflineRun:
    """Like :func:`run_intent` when the class probabilities are already computed (a
    batched ``predict_proba``): each row goes through the firmware's Classifier adapter
    (permille rounding), filter and thresholds."""
    return run_intent(_passthrough, open_index, np.asarray(proba, dtype=np.float64),
                      l_open, l_close, window)


def p_open_permille(proba: np.ndarray, open_index: int) -> np.ndarray:
    """The firmware's permille rounding (``core.intent.Classifier.p_open``) of each row."""
    clf = intent.Classifier(_passthrough, open_index)
    return np.fromiter((clf.p_open(r) for r in np.asarray(proba).tolist()), dtype=np.int64,
                       count=len(proba))


def filtered(p_open: np.ndarray, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """(p_open2, full) per frame from the firmware's Intent stepped on permille p_open:
    everything the thresholds see, independent of the thresholds themselves."""
    it = intent.Intent(None, window, intent.Q, intent.Q)
    n = len(p_open)
    p2 = np.empty(n, dtype=np.int64)
    full = np.empty(n, dtype=bool)
    for k, p in enumerate(np.asarray(p_open).tolist()):
        it.step_p(p)
        p2[k] = it.p_open2
        full[k] = it.filter.full()
    return p2, full


@functools.lru_cache(maxsize=4096)
def _decisions(l_open: int, l_close: int) -> np.ndarray | None:
    """What the firmware's ``Thresholds.decide`` makes of every twice-filtered value
    0..2Q: CLOSE or OPEN whatever the previous command (it sets the command), or -1 where
    it answers with the previous command (it holds it); None if some value's answer
    depended on the previous command any other way."""
    decide = intent.Thresholds(l_open, l_close).decide
    out = np.empty(2 * intent.Q + 1, dtype=np.int8)
    for v in range(2 * intent.Q + 1):
        a, b = decide(v, intent.CLOSE), decide(v, intent.OPEN)
        if a == b:
            out[v] = a
        elif (a, b) == (intent.CLOSE, intent.OPEN):
            out[v] = -1
        else:
            return None
    out.flags.writeable = False
    return out


def commands_for(p_open2: np.ndarray, full: np.ndarray, l_open: int, l_close: int) -> np.ndarray:
    """Commands from a filtered stream under one threshold pair, with the firmware's
    ``Thresholds.decide`` and Intent's rule (hold CLOSE until the window is full). Equal to
    :func:`run_intent` with those thresholds (checked in ``tests/test_thresholds.py``);
    used by the threshold grid, which filters once and thresholds many times.

    ``decide(p2, previous)`` is asked once per possible p2 and previous command (and the
    answers kept per pair): a value it answers CLOSE (or OPEN) whatever the previous
    command sets the command, one it answers with the previous command holds it, so the
    stream is a forward fill of the set frames (if some value's answer depended on the
    previous command any other way, the frame-by-frame loop is used)."""
    p2 = np.asarray(p_open2, dtype=np.int64)
    ok = np.asarray(full, dtype=bool)
    out = np.full(p2.size, intent.CLOSE, dtype=np.int8)
    if p2.size == 0:
        return out
    table = _decisions(int(l_open), int(l_close))
    if table is None or p2.min() < 0 or p2.max() > 2 * intent.Q:
        return _commands_loop(p2, ok, intent.Thresholds(l_open, l_close).decide)
    s = np.where(ok, table[p2], -1)
    idx = np.where(s >= 0, np.arange(s.size), -1)
    np.maximum.accumulate(idx, out=idx)
    have = idx >= 0
    out[have] = s[idx[have]]
    return out


def _commands_loop(p2: np.ndarray, ok: np.ndarray, decide: Callable[[int, int], int]
                   ) -> np.ndarray:
    out = np.empty(len(p2), dtype=np.int8)
    cmd = intent.CLOSE
    for k, (v, f) in enumerate(zip(p2.tolist(), ok.tolist(), strict=True)):
        if f:
            cmd = decide(v, cmd)
        out[k] = cmd
    return out


def offline_commands(score: Score, open_index: int, X: np.ndarray, window: int,
                     l_open: int, l_close: int) -> np.ndarray:
    """The same frames through the firmware's own intent code, under CPython."""
    return run_intent(score, open_index, np.asarray(X), l_open, l_close, window).command.astype(
        int)


def ground_truth(rec: Recording, t0_us: int, t_us: np.ndarray) -> np.ndarray:
    """Label (0 close / 1 open) in force at each device time, from the replay timeline."""
    idx = np.clip(np.round((t_us - t0_us) / 1e6 * rec.rate_hz).astype(int), 0, len(rec) - 1)
    return metrics.intent_to_label(rec.intent[idx])


# ----------------------------------------------------------------------------- scoring


sustained_spurious = metrics.sustained_spurious  # one implementation (host.metrics)


def score(cmd: np.ndarray, frame_labels: np.ndarray, t_s: np.ndarray) -> dict[str, Any]:
    """The paper's metrics plus the field's on the labelled frames: accuracy, correct
    events (850 ms), per-event latency, spurious changes per minute (all, and during
    sustained intent), confusion of commands against labels."""
    keep = frame_labels != lb.UNLABELLED
    c = np.asarray(cmd)[keep].astype(np.int8)
    g = np.asarray(frame_labels)[keep].astype(np.int8)
    t = np.asarray(t_s)[keep]
    if c.size < 2:
        raise Refused("fewer than two labelled frames to score")
    s: dict[str, Any] = metrics.summary(c, g, t)
    rep = metrics.correct_events(c, g, t)
    s["events"] = [
        {"t_s": r.event.t_s, "label": metrics.LABEL_NAMES[r.event.label],
         "correct": r.correct, "latency_s": r.latency_s, "reason": r.reason}
        for r in rep.results
    ]
    sus = metrics.sustained_spurious(c, g, t)
    s["n_sustained_spurious"] = int(sus.size)
    s["sustained_spurious_per_min"] = sus.size / (float(s["duration_s"]) / 60.0)
    s["n_unlabelled_frames"] = int((~keep).sum())
    return s


# --------------------------------------------------------------------- model packages


@dataclass(frozen=True)
class ModelPackage:
    dir: Path
    manifest: dict[str, Any]
    score: Score

    @property
    def l_open(self) -> int:
        return int(self.manifest.get("l_open", config.DEFAULTS["l_open"]))

    @property
    def l_close(self) -> int:
        return int(self.manifest.get("l_close", config.DEFAULTS["l_close"]))

    @property
    def window(self) -> int:
        return intent.window_frames(
            self.manifest.get("median_window_s", config.DEFAULTS["median_window_s"]), FRAME_HZ)

    @property
    def emg_mode(self) -> int | None:
        return (self.manifest.get("features") or {}).get("emg_mode")

    @property
    def spec(self) -> dict[str, Any]:
        """The feature spec the model was trained on (what the device computes for it)."""
        return dict(self.manifest.get("features") or {})

    @property
    def reference(self) -> list | None:
        """The training donning's calibration figures (``core.donning``), if it has them."""
        return self.manifest.get("donning_reference")


def load_package(path: str | Path) -> ModelPackage:
    """A model package for offline use, scored by what the device runs: for the m2cgen
    backend the generated ``model.py`` (the source of the device's ``model.mpy``), for the
    compact backend the firmware's own ``core.forest`` walking ``forest.bin``. ``path``
    may be the package folder or a training output folder holding ``package/``."""
    d = Path(path)
    if (d / "package" / "manifest.json").is_file():
        d = d / "package"
    mf = d / "manifest.json"
    if not mf.is_file():
        raise FileNotFoundError(f"{path}: no model package (no manifest.json)")
    try:
        manifest, _ = hpackage.listed_files(d)
    except hpackage.PackageError as e:
        raise Refused(str(e)) from None
    if not isinstance(manifest, dict):
        raise Refused(f"{mf}: the manifest is not an object")
    if manifest.get("backend") == "compact":  # data, read by bounded code: anyone's will do
        from core import forest
        try:
            fo = forest.load(str(d / "forest.bin"), False)
        except (OSError, forest.ForestError) as e:
            raise Refused(f"{d / 'forest.bin'}: {e}") from None
        return ModelPackage(dir=d, manifest=manifest, score=fo)
    backend = manifest.get("backend")
    if backend not in ("m2cgen", "native"):
        raise Refused(f"{mf}: unknown model backend {backend!r}")
    src = d / "model.py"
    if not src.is_file():
        raise Refused(f"{d}: a {backend} package without the model.py its build left: "
                      "evaluate the training output it came from")
    # code: run only what this computer built, and exactly the bytes the seal was checked
    # over (REVIEW11 R11-9): read once, compiled here and run in a fresh module. No import
    # system: no __pycache__ .pyc to stand in for model.py, no second read to race.
    try:
        code = hpackage.built_contents(d).get(hpackage.CODE)
    except hpackage.PackageError:
        code = None
    if code is None:
        raise Refused(f"{d}: its model.py was not built on this computer (or was changed "
                      "since): not run. Train it here, or export it with the compact "
                      "backend (data, not code)")
    module = types.ModuleType(f"_orthosis_model_{abs(hash(str(src.resolve())))}")
    module.__file__ = str(src)
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10_000))
    try:
        exec(compile(code, str(src), "exec", dont_inherit=True), module.__dict__)
    finally:
        sys.setrecursionlimit(old)
    score = getattr(module, "score", None)
    if not callable(score):
        raise Refused(f"{src}: no score() in the model")
    return ModelPackage(dir=d, manifest=manifest, score=score)


@dataclass(frozen=True)
class Evaluation:
    """One model over one session: per-frame trace and the metrics."""

    session: Session
    frames: SessionFrames
    run: OfflineRun
    l_open: int
    l_close: int
    metrics: dict[str, Any]
    model_id: str

    def to_json(self) -> dict[str, Any]:
        return {
            "session": self.session.name,
            "source": self.session.rec.source,
            "subject": self.session.subject,
            "labelling": self.frames.scheme,
            "with_device": self.frames.scheme == lb.TABLE1,
            "model_id": self.model_id,
            "l_open": self.l_open / intent.Q,
            "l_close": self.l_close / intent.Q,
            "n_frames": len(self.frames),
            "metrics": self.metrics,
        }


def evaluate(pkg: ModelPackage, session: Session, *, l_open: int | None = None,
             l_close: int | None = None, scheme: str = "auto", cmap: Any = None,
             progress: bool | None = False) -> Evaluation:
    """Run a model package over a session on the firmware's feature and intent code and
    score it. ``l_open`` / ``l_close`` (permille) override the package's thresholds;
    ``cmap`` is the donning calibration the device applies (``core.donning.ChannelMap``)."""
    if pkg.emg_mode is not None and pkg.emg_mode != session.rec.emg_mode:
        raise Refused(f"model expects EMG mode {pkg.emg_mode:#04x}, session "
                      f"{session.name} is mode {session.rec.emg_mode:#04x}")
    fr = session_frames(session, scheme, pkg.spec or None, cmap)
    if len(fr) < 2:
        raise Refused(f"session {session.name} is too short to make feature frames")
    lo = pkg.l_open if l_open is None else int(l_open)
    lc = pkg.l_close if l_close is None else int(l_close)
    run = run_intent(pkg.score, int(pkg.manifest["open_index"]), fr.X, lo, lc, pkg.window,
                     progress)
    m = score(run.command, fr.labels, fr.t_s)
    return Evaluation(session=session, frames=fr, run=run, l_open=lo, l_close=lc, metrics=m,
                      model_id=str(pkg.manifest.get("model_id", "?")))
