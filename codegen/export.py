"""Export a fitted binary RandomForestClassifier as a verified model package for a board.

    out_dir/model.py       m2cgen's source, kept on the host as the reference (never flashed)
    out_dir/model.mpy      backend "m2cgen": mpy-cross bytecode the device imports
    out_dir/forest.bin     backend "compact": flat arrays for core.forest (codegen/compact.py)
    out_dir/manifest.json  what the model is, what it expects, how to check every file

Either way the device gets `score(x)`: a list of ints (one per feature) in, the class
probabilities in `classes_` order out; `manifest["open_index"]` says which entry is OPEN.

Backend choice (`backend="auto"`, what `orthosis train`, make flash/replay/demo ship): the
compact forest, if it fits the profile's budgets (codegen/budget.py, measured in the
MicroPython unix port), else the model is refused with the numbers. It is the one backend
whose per-frame path allocates nothing (core.intent: integer permille; m2cgen's score builds
lists and floats, ~2 KB a frame for 10 trees, so garbage collection would fall inside
control steps), and it needs the least RAM and flash, so m2cgen never fits where it does
not. m2cgen (and native) ship only when asked for; every backend's per-frame allocation,
measured through core.intent.Classifier.p_open, is in the manifest's `budget`.
Given frames (`verify_X`), export also checks the shipped backend against scikit-learn on
every one of them, run by MicroPython: the same decisions and probabilities within 1e-6
(compact: also bit-equal to its host walk, and no decision changed in single precision), and
refuses a model that fails.

The source is m2cgen's, unmodified: it already runs under MicroPython (`add_vectors` is
`[sum(i) for i in zip(v1, v2)]`; zip and sum over tuples exist there) and adds the tree
votes in sklearn's order, so the vote sums are bit-identical to sklearn's. Only the final
averaging differs: m2cgen multiplies by 1/n where sklearn divides by n (an ulp or so); both
are monotone and apply to both classes alike, so neither can reorder the two classes.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import m2cgen
import numpy as np
import sklearn
from sklearn.ensemble import RandomForestClassifier
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import check_is_fitted

from codegen import budget, compact, native
from codegen.errors import CodegenError
from codegen.measure import compact_loader, m2cgen_loader, predict
from codegen.mpy import compile_mpy, mpy_cross_version
from host.firmware import use_firmware

use_firmware()
from core import config, featspec, features  # noqa: E402

FORMAT = 2
OPEN_LABEL, CLOSE_LABEL = 1, 0
ENTRY = {"m2cgen": "model.mpy", "compact": "forest.bin", "native": "model.mpy"}
BACKENDS = tuple(ENTRY)
AUTO = ("compact",)  # no allocation per frame; m2cgen and native only when asked for
DEFAULT_PROFILE = "esp32s3"
# m2cgen's .mpy holds ~31 B of RAM per node (10x8 forest, 650 nodes: 20 KB); below 20 B/node
# times the nodes already over budget it is not worth an mpy-cross run (minutes on big ones)
M2CGEN_MIN_RAM_PER_NODE = 20
SELF_TEST_ROWS = 3
RESERVED = frozenset({
    "format", "model_id", "backend", "classes", "open_index", "n_features", "n_estimators",
    "max_depth", "n_nodes", "sklearn", "m2cgen", "mpy_cross", "created", "files",
    "training_data", "profile", "budget", "compact", "verified", "self_test", "native",
})

__all__ = ["CodegenError", "Package", "export_forest", "check_forest", "host_score"]


@dataclass(frozen=True)
class Package:
    dir: Path
    manifest: dict[str, Any]
    paths: dict[str, Path] = field(default_factory=dict)
    budgets: list[budget.Budget] = field(default_factory=list)  # every backend considered

    @property
    def backend(self) -> str:
        return str(self.manifest["backend"])

    @property
    def entry(self) -> Path:
        return self.paths[ENTRY[self.backend]]

    @property
    def mpy(self) -> Path:
        if "model.mpy" not in self.paths:
            raise CodegenError(f"package {self.dir} ships the {self.backend} backend, no .mpy")
        return self.paths["model.mpy"]

    def flashed(self) -> list[str]:
        """What goes to the device: the manifest and the files it lists."""
        return ["manifest.json", *self.manifest["files"]]


def _split_thresholds(model: RandomForestClassifier) -> np.ndarray:
    parts = [t.tree_.threshold[t.tree_.children_left >= 0] for t in model.estimators_]
    return np.concatenate(parts) if parts else np.empty(0)


def check_forest(model: object) -> None:
    """Refuse anything but a fitted binary {0, 1} RandomForestClassifier on integer features."""
    if not isinstance(model, RandomForestClassifier):
        raise CodegenError(
            f"expected a fitted sklearn RandomForestClassifier, got {type(model).__name__}")
    try:
        check_is_fitted(model)
    except NotFittedError as e:
        raise CodegenError("the RandomForestClassifier is not fitted; call fit() first") from e
    if getattr(model, "n_outputs_", 1) != 1:
        raise CodegenError(f"expected a single-output classifier, got {model.n_outputs_} outputs")
    classes = np.asarray(model.classes_)
    if classes.dtype.kind not in "iub" or sorted(classes.tolist()) != [CLOSE_LABEL, OPEN_LABEL]:
        raise CodegenError(
            f"expected a binary classifier with integer labels 0 (CLOSE) and 1 (OPEN), got "
            f"classes_={classes.tolist()}; remap the labels before fitting")
    thr = _split_thresholds(model)
    if not np.all(np.isfinite(thr)) or np.any(thr * 2 != np.round(thr * 2)):
        bad = thr[thr * 2 != np.round(thr * 2)][:3].tolist()
        raise CodegenError(
            "expected a forest trained on integer-valued features (every split threshold a "
            f"multiple of 0.5), found thresholds such as {bad}")


def forest_stats(model: RandomForestClassifier) -> dict[str, int]:
    trees = [t.tree_ for t in model.estimators_]
    return {
        "n_features": int(model.n_features_in_),
        "n_estimators": len(trees),
        "max_depth": max(int(t.max_depth) for t in trees),
        "n_nodes": sum(int(t.node_count) for t in trees),
    }


@contextmanager
def _recursion_limit(limit: int) -> Iterator[None]:
    """m2cgen recurses over its AST; the vote sum nests one level per tree."""
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, limit))
    try:
        yield
    finally:
        sys.setrecursionlimit(old)


GENERATED = ("# Generated by m2cgen from a trained forest (codegen/export.py): not for lint\n"
             "# ruff: noqa\n")


def generate_source(model: RandomForestClassifier) -> str:
    """m2cgen's Python for the forest, marked as generated: a package written inside a
    checkout (a clinic's --workdir) leaves `make lint` clean. Comments are not in the .mpy."""
    depth = forest_stats(model)["max_depth"]
    with _recursion_limit(1000 + 20 * (len(model.estimators_) + depth)):
        return GENERATED + m2cgen.export_to_python(model, function_name="score")


def file_entry(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def data_hash(X: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """sha256 of the training frames: X then y, as C-order little-endian int64."""
    X, y = np.asarray(X), np.asarray(y)
    if X.ndim != 2 or y.shape != (X.shape[0],):
        raise CodegenError(f"train_data must be X (n, f) and y (n,), got {X.shape}, {y.shape}")
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(X, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(y, dtype="<i8").tobytes())
    return {"sha256": h.hexdigest(), "rows": int(X.shape[0]), "open_rows": int(np.sum(y == 1)),
            "encoding": "X then y, C-order little-endian int64"}


def device_spec(model: RandomForestClassifier, extra: dict[str, Any]) -> dict[str, Any]:
    """Feature spec and control parameters, checked here so the device never sees a package
    it must refuse for its form; L_O, L_C and the filter window default to the firmware's."""
    spec = extra.get("features")
    n = int(model.n_features_in_)
    if not isinstance(spec, dict) or not {"emg_mode", "rate_hz", "channels"} <= set(spec):
        raise CodegenError("extra_manifest['features'] must give emg_mode, rate_hz and channels "
                           f"(the device refuses a package without them), got {spec!r}")
    if spec["emg_mode"] not in (0x01, 0x03):
        raise CodegenError(f"features.emg_mode must be 0x01 or 0x03, got {spec['emg_mode']!r}")
    if list(spec["channels"]) != list(range(features.CHANNELS)):
        raise CodegenError(f"features.channels {spec['channels']!r} must be 0..7 in order")
    if spec["emg_mode"] == 0x03 and "kind" not in spec \
            and not isinstance(spec.get("envelope_window"), int):
        raise CodegenError("features.envelope_window (raw samples per envelope) is required "
                           "for EMG mode 0x03")
    try:  # what the device will build from it (core.modelpkg.check_spec)
        ex = featspec.from_spec(spec, spec["emg_mode"])
    except ValueError as e:
        raise CodegenError(f"features: the device would refuse this spec: {e}") from None
    if ex.n_features != n:
        raise CodegenError(f"features: the spec makes {ex.n_features} features, the model "
                           f"takes {n}")
    cfg = config.DEFAULTS
    out = {k: extra.get(k, cfg[k]) for k in ("l_open", "l_close", "median_window_s")}
    for k in ("l_open", "l_close"):
        if not isinstance(out[k], int) or not 0 <= out[k] <= 1000:
            raise CodegenError(f"{k} must be permille 0..1000, got {out[k]!r}")
    if not isinstance(out["median_window_s"], (int, float)) or not out["median_window_s"] > 0:
        raise CodegenError(f"median_window_s must be > 0, got {out['median_window_s']!r}")
    return out


def build_manifest(model: RandomForestClassifier, model_id: str, files: dict[str, Path],
                   extra: dict[str, Any], fields: dict[str, Any]) -> dict[str, Any]:
    """`extra` was checked against RESERVED by export_forest, before any compiling."""
    classes = [int(c) for c in model.classes_]
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "model_id": model_id,
        "backend": fields["backend"],
        "classes": classes,
        "open_index": classes.index(OPEN_LABEL),
        **forest_stats(model),
        "sklearn": sklearn.__version__,
        "m2cgen": m2cgen.__version__,
        "mpy_cross": mpy_cross_version(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    manifest.update(extra)
    manifest.update({k: v for k, v in fields.items() if k != "backend"})
    manifest["files"] = {name: file_entry(p) for name, p in files.items()}
    return manifest


def _write_json(path: Path, manifest: dict[str, Any]) -> None:
    try:
        text = json.dumps(manifest, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise CodegenError(f"manifest is not plain JSON: {e}") from e
    path.write_text(text + "\n")


def _int_rows(X: np.ndarray | None, n_features: int, what: str) -> np.ndarray | None:
    if X is None:
        return None
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != n_features or len(X) == 0:
        raise CodegenError(f"{what} must be non-empty rows of {n_features} features, got "
                           f"shape {X.shape}")
    Xi = np.rint(X).astype(np.int64)
    if not np.array_equal(Xi, X):
        raise CodegenError(f"{what} must hold integer features, as the device computes them")
    if Xi.min() < 0 or Xi.max() > compact.FEATURE_MAX:
        raise CodegenError(f"{what} has features outside 0..{compact.FEATURE_MAX}, which the "
                           "device never computes (both EMG modes give 16-bit envelopes)")
    return Xi


def _self_test_rows(model: RandomForestClassifier, X: np.ndarray | None) -> list[list[int]]:
    """A few rows spanning the model's range, for the device's boot self-test."""
    if X is None:
        return []
    p1 = model.predict_proba(X)[:, 1]
    order = np.argsort(p1, kind="stable")
    pick = sorted({int(order[0]), int(order[len(order) // 2]), int(order[-1])})
    return [X[i].tolist() for i in pick[:SELF_TEST_ROWS]]


def _try_m2cgen(model: RandomForestClassifier, paths: dict[str, Path], profile: str,
                force: bool) -> budget.Budget:
    n_nodes = forest_stats(model)["n_nodes"]
    b = budget.new("m2cgen", profile)
    floor = M2CGEN_MIN_RAM_PER_NODE * n_nodes
    if not force and floor > b.ram_budget:
        return budget.skipped("m2cgen", profile,
                              f"not compiled: {n_nodes} nodes at >= {M2CGEN_MIN_RAM_PER_NODE} B "
                              f"per node hold >= {floor} B of RAM, over the {b.ram_budget} B "
                              "model budget")
    compile_mpy(paths["model.py"], paths["model.mpy"])
    return budget.measure("m2cgen", profile, m2cgen_loader(paths["model.mpy"]), ["model.mpy"],
                          n_features=int(model.n_features_in_))


def _try_compact(model: RandomForestClassifier, paths: dict[str, Path], profile: str,
                 cf: compact.CompactForest) -> budget.Budget:
    paths["forest.bin"].write_bytes(compact.to_bytes(cf))
    b = budget.measure("compact", profile, compact_loader(paths["forest.bin"]), ["forest.bin"],
                       n_features=cf.n_features)
    b.extra = {"array_bytes": cf.array_bytes()}
    return b


def _try_native(model: RandomForestClassifier, paths: dict[str, Path], profile: str,
                arch: str) -> budget.Budget:
    native.build(model, paths["model.mpy"], arch)  # another CPU's code will not load here
    return budget.measure("native", profile, m2cgen_loader(paths["model.mpy"]), ["model.mpy"],
                          n_features=int(model.n_features_in_))


def m2cgen_proba(model: RandomForestClassifier, X: np.ndarray,
                 dtype: type = np.float64) -> np.ndarray:
    """What m2cgen's code computes, in `dtype`: each tree's leaf vector (its literal rounded
    to dtype, as a single-precision port parses it), summed in tree order, times 1/n."""
    X = np.asarray(X)
    acc = np.zeros((len(X), len(model.classes_)), dtype)
    for est in model.estimators_:
        leaves = est.tree_.apply(X.astype(np.float32))
        acc = (acc + est.tree_.value[leaves, 0, :].astype(dtype)).astype(dtype)
    return (acc * dtype(1.0 / len(model.estimators_))).astype(dtype)


def float32_decision_mismatches(model: RandomForestClassifier, backend: str, X: np.ndarray,
                                cf: compact.CompactForest | None = None) -> int:
    """Rows whose decision a single-precision port (the ESP32's) makes differently from
    scikit-learn, with the shipped backend's arithmetic."""
    P = (compact.predict_proba(cf, X, np.float32) if backend == "compact" and cf is not None
         else m2cgen_proba(model, X, np.float32))
    return int(np.sum(model.classes_[np.argmax(P, axis=1)] != model.predict(X)))


def verify_on_device(model: RandomForestClassifier, backend: str, path: Path, X: np.ndarray,
                     cf: compact.CompactForest | None = None, heapsize: str = "2M"
                     ) -> dict[str, Any]:
    """The shipped backend run by MicroPython on every row of X, against scikit-learn:
    decisions equal, probabilities within 1e-6 (compact: bit-equal to the host walk too).
    Raises CodegenError on any difference; returns the figures for the manifest."""
    loader = compact_loader(path) if backend == "compact" else m2cgen_loader(path)
    P = predict(loader, X, heapsize, timeout=300)
    Q = model.predict_proba(X)
    err = float(np.max(np.abs(P - Q)))
    decided = model.classes_[np.argmax(P, axis=1)]
    bad = np.flatnonzero(decided != model.predict(X))
    out: dict[str, Any] = {"rows": int(len(X)), "interpreter": "micropython unix port",
                           "max_abs_error": err, "decision_mismatches": int(bad.size)}
    if cf is not None:
        same = np.array_equal(P, compact.predict_proba(cf, X))
        out["bit_equal_to_host"] = bool(same)
        if not same:
            raise CodegenError("the compact forest under MicroPython differs from its host walk")
    if err > compact.TOLERANCE or bad.size:
        raise CodegenError(f"{backend} under MicroPython differs from scikit-learn on "
                           f"{len(X)} rows: max |dp| {err:.3g}, {bad.size} decisions differ "
                           f"(first rows {bad[:5].tolist()})")
    out["float32_decision_mismatches"] = float32_decision_mismatches(model, backend, X, cf)
    if out["float32_decision_mismatches"]:
        raise CodegenError(f"in single precision (ESP32 floats) {backend} decides "
                           f"{out['float32_decision_mismatches']} of {len(X)} rows otherwise "
                           "than scikit-learn")
    return out


def export_forest(model: RandomForestClassifier, out_dir: Path, *, model_id: str,
                  extra_manifest: dict[str, Any], profile: str = DEFAULT_PROFILE,
                  backend: str = "auto", train_data: tuple[np.ndarray, np.ndarray] | None = None,
                  verify_X: np.ndarray | None = None, arch: str = native.ARCH) -> Package:
    """Write the package for `model` and board `profile` into `out_dir`.

    backend: "auto" (the compact forest: allocates nothing per frame), "compact", "m2cgen"
    or "native"; a backend that does not fit the profile is refused (CodegenError naming
    the numbers).
    train_data: (X, y) the model was fitted on: hashed into the manifest, and its rows join
    the exactness check and the boot self-test. verify_X: more rows (e.g. the test frames)
    to check the shipped backend on, under MicroPython. arch: the CPU of a native package
    (backend="native"; default the emulator's x86), recorded in its manifest.
    """
    check_forest(model)
    if not model_id or not isinstance(model_id, str):
        raise CodegenError(f"model_id must be a non-empty string, got {model_id!r}")
    if backend not in ("auto", *BACKENDS):
        raise CodegenError(f"backend must be auto, {', '.join(BACKENDS)}, got {backend!r}")
    extra = dict(extra_manifest)
    clash = sorted(RESERVED & set(extra))
    if clash:
        raise CodegenError(f"extra_manifest may not set reserved keys {clash}")
    control = device_spec(model, extra)
    budget.profile(profile)
    n = int(model.n_features_in_)
    Xt = _int_rows(train_data[0], n, "train_data X") if train_data is not None else None
    Xv = _int_rows(verify_X, n, "verify_X")
    rows = [a for a in (Xt, Xv) if a is not None]
    X_check = np.concatenate(rows) if rows else None

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"model.py": out / "model.py", "model.mpy": out / "model.mpy",
             "forest.bin": out / "forest.bin", "manifest.json": out / "manifest.json"}
    for name in ("model.mpy", "forest.bin", "manifest.json"):  # no stale backend files
        paths[name].unlink(missing_ok=True)
    paths["model.py"].write_text(generate_source(model))
    cf = compact.from_sklearn(model)

    tried: list[budget.Budget] = []
    chosen = None
    for name in (AUTO if backend == "auto" else (backend,)):
        if name == "m2cgen":
            b = _try_m2cgen(model, paths, profile, force=backend == "m2cgen")
        elif name == "native":
            b = _try_native(model, paths, profile, arch)
        else:
            b = _try_compact(model, paths, profile, cf)
        tried.append(b)
        if b.fits:
            chosen = b
            break
    if chosen is None:
        raise budget.refuse(tried)
    shipped = ENTRY[chosen.backend]
    for name in ENTRY.values():
        if name != shipped:
            paths[name].unlink(missing_ok=True)
    paths = {k: v for k, v in paths.items() if k in ("model.py", "manifest.json", shipped)}

    fields: dict[str, Any] = {"backend": chosen.backend, **control, "profile": profile,
                              "budget": chosen.as_dict(),
                              "training_data": data_hash(*train_data) if train_data else None}
    if chosen.backend == "native":
        fields["native"] = {"arch": arch, "source": "m2cgen C, py/dynruntime.mk of MicroPython "
                            f"v{native.unixport.VERSION}"}
    if chosen.backend == "compact":
        fields["compact"] = {"scale": compact.fw.SCALE, "n_nodes": cf.n_nodes,
                             "n_internal": cf.n_internal,
                             "encoding": f"core/forest.py v{compact.fw.VERSION}"}
    if X_check is not None:
        if chosen.backend == "compact":
            host = compact.check_exact(model, cf, X_check)
            if not host["ok"]:
                raise CodegenError(f"the compact forest is not exact on the given frames: {host}")
            fields["compact"]["check"] = {k: v for k, v in host.items() if k != "ok"}
        fields["verified"] = verify_on_device(model, chosen.backend, paths[shipped], X_check,
                                              cf if chosen.backend == "compact" else None)
    test_rows = _self_test_rows(model, X_check)
    if test_rows:
        T = np.asarray(test_rows)
        p1 = (compact.predict_proba(cf, T)[:, 1] if chosen.backend == "compact"
              else model.predict_proba(T)[:, 1])
        fields["self_test"] = {"rows": test_rows, "p1": [float(v) for v in p1]}
    manifest = build_manifest(model, model_id, {shipped: paths[shipped]}, extra, fields)
    _write_json(paths["manifest.json"], manifest)
    from host import package as hpackage

    # this computer built it: `orthosis evaluate` may run its model.py, and an install may
    # sign it for a device (the seal covers the manifest and every file: written last)
    hpackage.seal(out)
    pkg = Package(dir=out, manifest=manifest, paths=paths, budgets=tried)
    total = sum((out / f).stat().st_size for f in pkg.flashed())
    if total > chosen.flash_budget:
        raise CodegenError(f"the package needs {total} B of flash with its manifest, over the "
                           f"{chosen.flash_budget} B budget of {profile}")
    return pkg


def host_score(pkg: Package, model: RandomForestClassifier) -> Callable[[list[int]], list[float]]:
    """score() as the device computes it, for the host's offline evaluation: the compact
    forest through the firmware's own core.forest under CPython (bit-identical to the
    device); for m2cgen, scikit-learn's (its .mpy agrees within 1e-6, same decisions)."""
    if pkg.backend == "compact":
        from core import forest

        return forest.load(str(pkg.entry))  # callable, and core.intent uses its permille
    return lambda x: model.predict_proba(np.asarray([x]))[0].tolist()
