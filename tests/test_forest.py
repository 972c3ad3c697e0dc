"""The compact layout (codegen/compact.py) against the firmware's walker (core/forest.py)
under CPython, and against scikit-learn's trees. The walker's own cases, under both
interpreters, are tests/mp/forest_cases.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from codegen import compact
from codegen.errors import CodegenError
from core import forest
from host import train


def _fit(X, y, **kw) -> RandomForestClassifier:
    return RandomForestClassifier(random_state=0, **kw).fit(X, y)


@pytest.fixture(scope="module")
def real(split):
    X = np.concatenate([split.train.X, train.frames(split.test).X])
    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    return model, X


def test_firmware_walk_equals_numpy_walk_on_real_frames(real, tmp_path: Path) -> None:
    model, X = real
    cf = compact.from_sklearn(model)
    path = tmp_path / "forest.bin"
    path.write_bytes(compact.to_bytes(cf))
    f = forest.load(str(path))
    assert (f.n_trees, f.n_nodes, f.n_features) == (10, cf.n_nodes, 8)
    assert not f.fast  # CPython: the bytecode walk
    rows = X[:: 7]
    acc = compact.accumulate(cf, rows)
    P = compact.predict_proba(cf, rows)
    for i, x in enumerate(rows.tolist()):
        assert f.accumulate(x) == acc[i]
        p = f.score(x)
        assert p[0] == P[i, 0] and p[1] == P[i, 1]  # bit-identical, not close


def test_leaves_and_paths_follow_sklearn(real) -> None:
    """Each tree alone: the leaf the layout reaches is sklearn's apply() leaf."""
    model, X = real
    rows = X[:500]
    for est in model.estimators_[:3]:
        one = RandomForestClassifier(n_estimators=1)
        one.estimators_, one.n_features_in_ = [est], 8
        cf = compact.from_sklearn(one)
        got = compact.accumulate(cf, rows)
        leaves = est.tree_.apply(rows.astype(np.float32))
        want = np.rint(est.tree_.value[leaves, 0, 1] * forest.SCALE).astype(np.int64)
        np.testing.assert_array_equal(got, want)


def test_half_thresholds_are_exact_at_the_boundary() -> None:
    """sklearn splits integer features at k + 0.5 (x <= k left); the emlearn-style
    `x < int(t)` would send x == k right. Rows sit on every threshold and one above it."""
    rng = np.random.default_rng(3)
    X = rng.integers(-40, 41, size=(600, 3))
    y = ((X[:, 0] > 3) ^ (X[:, 1] < -7) ^ (X[:, 2] > 0)).astype(int)
    model = _fit(X, y, n_estimators=5)
    thr = np.concatenate([t.tree_.threshold[t.tree_.children_left >= 0]
                          for t in model.estimators_])
    assert np.any(thr < 0) and np.all(thr * 2 == np.round(thr * 2))
    edge = np.repeat(np.floor(thr).astype(int)[:, None], 3, axis=1)
    rows = np.concatenate([X, edge, edge + 1])
    r = compact.check_exact(model, compact.from_sklearn(model), rows)
    assert r["ok"] and r["decision_mismatches"] == 0, r


def test_threshold_word_floors_and_clamps() -> None:
    w = compact._threshold_word(5, -2.5)
    assert w >> forest.FEAT_SHIFT == 5 and (w & forest.VALUE_MASK) - forest.BIAS == -3
    assert (compact._threshold_word(0, 7.5) & forest.VALUE_MASK) - forest.BIAS == 7
    assert (compact._threshold_word(0, 1e12) & forest.VALUE_MASK) == forest.VALUE_MASK
    assert compact._threshold_word(0, -1e12) & forest.VALUE_MASK == 0
    assert compact.leaf_value(1.0) == forest.SCALE and compact.leaf_value(0.5) == 1 << 19


def test_layout_refuses_what_the_format_cannot_hold() -> None:
    rng = np.random.default_rng(0)
    X = rng.integers(0, 9, size=(200, 64))
    y = (X[:, 0] > 4).astype(int)
    with pytest.raises(CodegenError, match="at most 63 features"):
        compact.from_sklearn(_fit(X, y, n_estimators=1, max_depth=2))
