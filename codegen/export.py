"""Export a fitted binary RandomForestClassifier as a MicroPython package.

    out_dir/model.py       m2cgen's source, kept on the host for reference (never flashed)
    out_dir/model.mpy      mpy-cross bytecode: what the device imports (`model.score(x)`)
    out_dir/manifest.json  what the model is and how to check the files

`model.score(x)` takes a list of ints (one per feature) and returns the class-probability
list in `classes_` order; `manifest["open_index"]` says which entry is OPEN (label 1).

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
from collections.abc import Iterator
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

from codegen.errors import CodegenError
from codegen.mpy import compile_mpy, mpy_cross_version

FORMAT = 1
OPEN_LABEL, CLOSE_LABEL = 1, 0
FLASHED = ("model.mpy",)
RESERVED = frozenset({
    "format", "model_id", "classes", "open_index", "n_features", "n_estimators", "max_depth",
    "n_nodes", "sklearn", "m2cgen", "mpy_cross", "created", "files",
})

__all__ = ["CodegenError", "Package", "export_forest", "check_forest"]


@dataclass(frozen=True)
class Package:
    dir: Path
    manifest: dict[str, Any]
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def mpy(self) -> Path:
        return self.paths["model.mpy"]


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


def generate_source(model: RandomForestClassifier) -> str:
    depth = forest_stats(model)["max_depth"]
    with _recursion_limit(1000 + 20 * (len(model.estimators_) + depth)):
        return m2cgen.export_to_python(model, function_name="score")


def file_entry(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def build_manifest(model: RandomForestClassifier, model_id: str, files: dict[str, Path],
                   extra: dict[str, Any]) -> dict[str, Any]:
    clash = sorted(RESERVED & set(extra))
    if clash:
        raise CodegenError(f"extra_manifest may not set reserved keys {clash}")
    classes = [int(c) for c in model.classes_]
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "model_id": model_id,
        "classes": classes,
        "open_index": classes.index(OPEN_LABEL),
        **forest_stats(model),
        "sklearn": sklearn.__version__,
        "m2cgen": m2cgen.__version__,
        "mpy_cross": mpy_cross_version(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "files": {name: file_entry(p) for name, p in files.items()},
    }
    manifest.update(extra)
    return manifest


def _write_json(path: Path, manifest: dict[str, Any]) -> None:
    try:
        text = json.dumps(manifest, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise CodegenError(f"manifest is not plain JSON: {e}") from e
    path.write_text(text + "\n")


def export_forest(model: RandomForestClassifier, out_dir: Path, *, model_id: str,
                  extra_manifest: dict[str, Any]) -> Package:
    """Write model.py, model.mpy and manifest.json for `model` into `out_dir`."""
    check_forest(model)
    if not model_id or not isinstance(model_id, str):
        raise CodegenError(f"model_id must be a non-empty string, got {model_id!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"model.py": out / "model.py", "model.mpy": out / "model.mpy",
             "manifest.json": out / "manifest.json"}
    paths["model.py"].write_text(generate_source(model))
    compile_mpy(paths["model.py"], paths["model.mpy"])
    flashed = {name: paths[name] for name in FLASHED}
    manifest = build_manifest(model, model_id, flashed, dict(extra_manifest))
    _write_json(paths["manifest.json"], manifest)
    return Package(dir=out, manifest=manifest, paths=paths)
