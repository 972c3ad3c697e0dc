"""codegen: export a random forest, run model.mpy on the MicroPython unix port, compare.

(The compact and C backends, budgets and the package checks are in test_codegen_backends.)"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from pathlib import Path

import m2cgen
import numpy as np
import pytest
import sklearn
from sklearn.datasets import make_classification
from sklearn.ensemble import RandomForestClassifier, RandomForestRegressor

from codegen import budget, mpy
from codegen.errors import CodegenError
from codegen.export import Package, export_forest
from codegen.measure import measure_model_ram, mp_predict

HEAP = "192K"
HEAP_BYTES = 192 * 1024
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REAL_FILE = DATA / "myo-readings" / "12345-1" / "2.txt"
SPEC = {"emg_mode": 0x03, "rate_hz": 50, "channels": list(range(8)), "envelope_window": 40}
EXTRA = {"features": SPEC, "l_open": 650, "l_close": 550, "median_window_s": 0.4,
         "clinic": {"note": "any extra key rides along"}}


def int_data(n: int = 1500, seed: int = 0, flip: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """8 signed-byte features, binary 0/1 labels."""
    Xc, y = make_classification(n_samples=n, n_features=8, n_informative=5, n_redundant=1,
                                flip_y=flip, random_state=seed)
    X = np.clip(np.rint(Xc * 25), -128, 127).astype(np.int64)
    return X, y.astype(np.int64)


def real_data() -> tuple[np.ndarray, np.ndarray]:
    """The session file's labels are 0 and 2; remapped to 0/1 for these tests."""
    if not REAL_FILE.is_file():
        pytest.skip(f"real data not found: {REAL_FILE}")
    d = np.loadtxt(REAL_FILE, delimiter=",", dtype=np.int64)
    return d[:, :8], (d[:, 8] != 0).astype(np.int64)


def fit(X: np.ndarray, y: np.ndarray, **kw: object) -> RandomForestClassifier:
    return RandomForestClassifier(random_state=0, **kw).fit(X, y)


def export(model: RandomForestClassifier, out: Path, model_id: str = "m") -> Package:
    """m2cgen's package: shipped only when asked for (auto ships the compact forest)."""
    return export_forest(model, out, model_id=model_id, extra_manifest=EXTRA, backend="m2cgen")


def assert_matches_sklearn(model: RandomForestClassifier, pkg: Package, X: np.ndarray) -> int:
    """Decisions equal sklearn's on every row, probabilities within 1e-6; returns #ties."""
    P = mp_predict(pkg.mpy, X, HEAP)
    Q = model.predict_proba(X)
    assert P.shape == Q.shape
    np.testing.assert_allclose(P, Q, rtol=0, atol=1e-6)
    # numpy argmax takes the first maximum, as sklearn's predict does: classes_[0] wins ties.
    decided = model.classes_[np.argmax(P, axis=1)]
    mismatch = np.flatnonzero(decided != model.predict(X))
    assert mismatch.size == 0, f"rows {mismatch[:10]} decide differently: {P[mismatch[:3]]}"
    return int(np.sum(Q[:, 0] == Q[:, 1]))


@pytest.fixture(scope="module")
def real_10x8(tmp_path_factory: pytest.TempPathFactory) -> tuple[RandomForestClassifier,
                                                                 Package, np.ndarray]:
    X, y = real_data()
    model = fit(X[:4000], y[:4000], n_estimators=10, max_depth=8)
    pkg = export(model, tmp_path_factory.mktemp("real10"), "real-10x8")
    return model, pkg, X


@pytest.mark.parametrize(("n_estimators", "max_depth", "seed"),
                         [(1, 3, 0), (5, 4, 1), (10, 8, 2), (7, None, 3)])
def test_synthetic_forest_matches_sklearn(tmp_path: Path, n_estimators: int,
                                          max_depth: int | None, seed: int) -> None:
    X, y = int_data(seed=seed)
    model = fit(X[:1000], y[:1000], n_estimators=n_estimators, max_depth=max_depth)
    assert_matches_sklearn(model, export(model, tmp_path), X)


def test_real_forest_matches_sklearn_on_5000_rows(real_10x8) -> None:
    model, pkg, X = real_10x8
    assert_matches_sklearn(model, pkg, X[-5000:])


def test_ties_follow_numpy_argmax(tmp_path: Path) -> None:
    """Two unpruned trees on noisy labels: many rows get exactly [0.5, 0.5]."""
    X, y = int_data(seed=4, flip=0.4)
    model = fit(X[:800], y[:800], n_estimators=2)
    ties = assert_matches_sklearn(model, export(model, tmp_path), X)
    assert ties > 0


def test_manifest(real_10x8) -> None:
    model, pkg, _ = real_10x8
    m = json.loads((pkg.dir / "manifest.json").read_text())
    assert m == pkg.manifest
    assert m["format"] == 2 and m["model_id"] == "real-10x8"
    assert m["backend"] == "m2cgen" and m["profile"] == "esp32s3"
    assert m["classes"] == [0, 1] and m["open_index"] == 1
    assert m["n_estimators"] == 10 and m["n_features"] == 8
    assert m["max_depth"] == max(t.tree_.max_depth for t in model.estimators_) <= 8
    assert m["n_nodes"] == sum(t.tree_.node_count for t in model.estimators_)
    assert datetime.fromisoformat(m["created"]).utcoffset().total_seconds() == 0
    assert m["features"] == SPEC and m["clinic"] == EXTRA["clinic"]
    assert (m["l_open"], m["l_close"], m["median_window_s"]) == (650, 550, 0.4)
    assert m["sklearn"] == sklearn.__version__ and m["m2cgen"] == m2cgen.__version__
    assert "mpy v6" in m["mpy_cross"]
    b = m["budget"]
    assert b["fits"] and 0 < b["ram_bytes"] <= b["ram_budget"] and b["heap"] == HEAP_BYTES
    assert b["flash_bytes"] == m["files"]["model.mpy"]["bytes"]
    assert b["ram_note"] == budget.ram_note()
    assert m["training_data"] is None  # not given to this export
    assert set(m["files"]) == {"model.mpy"}
    assert pkg.flashed() == ["manifest.json", "model.mpy"]
    for name, entry in m["files"].items():
        data = (pkg.dir / name).read_bytes()
        assert entry == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    code = (pkg.dir / "model.py").read_text().splitlines()
    assert code[1] == "# ruff: noqa"  # generated: a package written in a checkout stays lint clean
    assert code[2].startswith("def add_vectors")


def test_mpy_is_reproducible_across_dirs(tmp_path: Path) -> None:
    X, y = int_data(seed=5)
    model = fit(X, y, n_estimators=3, max_depth=4)
    a, b = export(model, tmp_path / "a"), export(model, tmp_path / "b" / "deeper")
    assert a.mpy.read_bytes() == b.mpy.read_bytes()


def test_refuses_unfitted_model(tmp_path: Path) -> None:
    with pytest.raises(CodegenError, match="not fitted"):
        export(RandomForestClassifier(), tmp_path)


def test_refuses_multiclass_model(tmp_path: Path) -> None:
    X, y = int_data()
    y3 = (X[:, 0] > 10).astype(int) + (X[:, 1] > 10)
    with pytest.raises(CodegenError, match=r"binary classifier.*classes_=\[0, 1, 2\]"):
        export(fit(X, y3, n_estimators=2, max_depth=3), tmp_path)


def test_refuses_labels_other_than_0_1(tmp_path: Path) -> None:
    X, y = int_data()
    with pytest.raises(CodegenError, match=r"classes_=\[0, 2\]; remap"):
        export(fit(X, 2 * y, n_estimators=2, max_depth=3), tmp_path)


def test_refuses_regressor(tmp_path: Path) -> None:
    X, y = int_data()
    reg = RandomForestRegressor(n_estimators=2, max_depth=3, random_state=0).fit(X, y)
    with pytest.raises(CodegenError, match="RandomForestClassifier, got RandomForestRegressor"):
        export(reg, tmp_path)


def test_refuses_float_features(tmp_path: Path) -> None:
    X, y = int_data()
    with pytest.raises(CodegenError, match="integer-valued features"):
        export(fit(X / 7.0, y, n_estimators=2, max_depth=3), tmp_path)


def test_refuses_reserved_extra_keys(tmp_path: Path) -> None:
    X, y = int_data()
    model = fit(X, y, n_estimators=2, max_depth=3)
    with pytest.raises(CodegenError, match="reserved keys.*open_index"):
        export_forest(model, tmp_path, model_id="m", extra_manifest={"open_index": 0})


def test_ram_of_10_tree_depth_8_forest_fits_192k(real_10x8) -> None:
    _, pkg, _ = real_10x8
    r = measure_model_ram(pkg.mpy, HEAP)
    assert r["fits"] is True, r
    assert 0 < r["ram_bytes"] < HEAP_BYTES
    assert r["ram_bytes"] <= r["peak"] < HEAP_BYTES
    assert r["mpy_bytes"] == pkg.manifest["files"]["model.mpy"]["bytes"]
    assert len(r["score"]) == 2 and abs(sum(r["score"]) - 1) < 1e-9


def test_ram_reports_not_fitting_instead_of_raising(real_10x8) -> None:
    _, pkg, _ = real_10x8
    r = measure_model_ram(pkg.mpy, "16K")
    assert r["fits"] is False and "MemoryError" in r["error"]


def test_mp_predict_refuses_non_integer_rows(real_10x8) -> None:
    _, pkg, _ = real_10x8
    with pytest.raises(CodegenError, match="integer values"):
        mp_predict(pkg.mpy, np.full((2, 8), 0.5), HEAP)


def test_mpy_cross_error_carries_its_stderr(tmp_path: Path) -> None:
    src = tmp_path / "bad.py"
    src.write_text("def f(:\n")
    with pytest.raises(CodegenError, match="SyntaxError"):
        mpy.compile_mpy(src, tmp_path / "bad.mpy")


def test_mpy_cross_out_of_heap(real_10x8, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = real_10x8[1].paths["model.py"]  # ~190 KB of source: needs ~600 KiB of mpy-cross heap
    with pytest.raises(CodegenError, match="MemoryError"):
        mpy.compile_mpy(src, tmp_path / "small.mpy", heap="128K")
    monkeypatch.setattr(mpy, "auto_heap", lambda n: 128 * 1024)  # too small: must retry
    out = mpy.compile_mpy(src, tmp_path / "auto.mpy")
    assert out.read_bytes() == real_10x8[1].mpy.read_bytes()


def test_auto_heap_grows_with_source() -> None:
    assert mpy.auto_heap(200_000) is None
    assert mpy.auto_heap(1_000_000) >= 3_100_000
