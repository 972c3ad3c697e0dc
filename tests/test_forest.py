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
    assert (f.n_trees, f.n_internal, f.n_features) == (10, cf.n_internal, 8)
    internal = sum(int((t.tree_.children_left >= 0).sum()) for t in model.estimators_)
    assert cf.n_internal == internal and len(cf.leaves) == internal + 10  # leaves: I + 1 a tree
    assert cf.array_bytes() == 4 * 11 + 4 * internal + 3 * (internal + 10)
    assert not f.fast  # CPython: the bytecode walk
    rows = X[:: 7]
    acc = compact.accumulate(cf, rows)
    P = compact.predict_proba(cf, rows)
    for i, x in enumerate(rows.tolist()):
        assert f.accumulate(x) == acc[i]
        p = f.score(x)
        assert p[0] == P[i, 0] and p[1] == P[i, 1]  # bit-identical, not close
    np.testing.assert_array_equal([f.permille(x) for x in rows.tolist()],
                                  compact.permille(cf, rows))
    # the integer permille is the float path's rounding wherever that is not a tie
    q = np.floor(P[:, 1] * 1000 + 0.5).astype(int)
    assert np.array_equal(q, compact.permille(cf, rows))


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
    X = rng.integers(0, 81, size=(600, 3))
    y = ((X[:, 0] > 43) ^ (X[:, 1] < 33) ^ (X[:, 2] > 40)).astype(int)
    model = _fit(X, y, n_estimators=5)
    thr = np.concatenate([t.tree_.threshold[t.tree_.children_left >= 0]
                          for t in model.estimators_])
    assert np.all(thr * 2 == np.round(thr * 2))
    edge = np.repeat(np.floor(thr).astype(int)[:, None], 3, axis=1)
    rows = np.concatenate([X, edge, edge + 1])
    r = compact.check_exact(model, compact.from_sklearn(model), rows)
    assert r["ok"] and r["decision_mismatches"] == 0, r


def test_splits_no_device_feature_reaches_are_pruned() -> None:
    """A split below 0 or at 65535 and above sends every device feature (0..65535) one way:
    the layout keeps only that side, and still decides like sklearn on the whole range."""
    rng = np.random.default_rng(4)
    X = rng.integers(0, 65536, size=(1200, 3))
    X[:300, 0] = rng.integers(-300, 0, 300)
    X[300:600, 1] = rng.integers(65536, 70000, 300)
    X[600:900, 0] = 0  # sklearn splits midway: between a negative value and 0 is below 0
    X[900:, 1] = compact.FEATURE_MAX
    y = ((X[:, 0] < 0) | (X[:, 1] > 65535) | (X[:, 2] > 30000)).astype(int)
    model = _fit(X, y, n_estimators=4, max_depth=6)
    thr = np.concatenate([t.tree_.threshold[t.tree_.children_left >= 0]
                          for t in model.estimators_])
    assert np.any(thr < 0) and np.any(thr >= compact.FEATURE_MAX)
    cf = compact.from_sklearn(model)
    assert cf.n_internal < len(thr)
    inside = np.concatenate([np.clip(X, 0, compact.FEATURE_MAX),
                             [[0, 0, 0], [compact.FEATURE_MAX] * 3]])
    r = compact.check_exact(model, cf, inside)
    assert r["ok"], r
    with pytest.raises(CodegenError, match="outside 0..65535"):
        compact.accumulate(cf, X[:5])


def test_leaf_values_and_words() -> None:
    assert compact.leaf_value(1.0) == forest.SCALE and compact.leaf_value(0.5) == 1 << 19
    one = _fit(np.array([[3], [9]]), np.array([0, 1]), n_estimators=1, bootstrap=False)
    cf = compact.from_sklearn(one)
    w = int(cf.nodes[0])  # x <= 6 left (6.0 from sklearn's midpoint), both children leaves
    assert (w & forest.THRESHOLD_MASK, (w >> forest.LEFT_SHIFT) & forest.LEFT_MASK,
            bool(w & forest.RIGHT_LEAF), w >> forest.FEAT_SHIFT) == (6, 0, True, 0)
    assert cf.leaves.tolist() == [0, forest.SCALE] and w < 1 << 30


def test_layout_refuses_what_the_format_cannot_hold() -> None:
    rng = np.random.default_rng(0)
    X = rng.integers(0, 9, size=(200, 33))
    y = (X[:, 0] > 4).astype(int)
    with pytest.raises(CodegenError, match="at most 32 features"):
        compact.from_sklearn(_fit(X, y, n_estimators=1, max_depth=2))
