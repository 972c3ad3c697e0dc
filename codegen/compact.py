"""The compact backend: a fitted forest as the flat arrays `core.forest` walks.

`from_sklearn(model)` lays every tree out depth-first (left child = next node) in the
node-word encoding of `firmware/core/forest.py` (the one definition of the format, imported
here); `to_bytes` is the `forest.bin` the device loads. `accumulate` / `predict_proba` are
a vectorised numpy walk of exactly those arrays: integers, then the same single division
the firmware does, so its probabilities are bit-identical to the device's.

Exactness against scikit-learn: thresholds are exact (integer features, floor of a
multiple of 0.5); each leaf's class-1 fraction is rounded to a multiple of 2**-20, so a
probability is within 2**-21 of sklearn's (the mean of n errors each at most that), and a
decision can only differ from sklearn's where the two classes are within that of a tie:
`check_exact` measures both on given frames, and export refuses a forest that fails.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from sklearn.ensemble import RandomForestClassifier

from codegen.errors import CodegenError
from host.firmware import use_firmware

use_firmware()
from core import forest as fw  # noqa: E402

TOLERANCE = 1e-6


FEATURE_MAX = fw.FEATURE_MAX


@dataclass(frozen=True)
class CompactForest:
    n_features: int
    roots: np.ndarray  # uint32, first internal node of each tree, then n_internal
    nodes: np.ndarray  # uint32 node words, internal nodes only
    leaves: np.ndarray  # int64 leaf values (units of 1/SCALE), depth-first per tree

    @property
    def n_trees(self) -> int:
        return len(self.roots) - 1

    @property
    def n_internal(self) -> int:
        return len(self.nodes)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes) + len(self.leaves)

    @property
    def denom(self) -> int:
        return self.n_trees * fw.SCALE

    def array_bytes(self) -> int:
        return 4 * len(self.roots) + 4 * self.n_internal + fw.LEAF_BYTES * len(self.leaves)


def leaf_value(p1: float) -> int:
    return int(np.rint(p1 * fw.SCALE))


def _reachable(tree, node: int) -> int:
    """The node itself, or the one side of it a feature in 0..FEATURE_MAX can reach: a
    split below 0 always goes right, one at or above FEATURE_MAX always left."""
    left, right, thr = tree.children_left, tree.children_right, tree.threshold
    while left[node] >= 0:
        t = float(thr[node])
        if t < 0:
            node = int(right[node])
        elif t >= FEATURE_MAX:
            node = int(left[node])
        else:
            break
    return node


def _tree(tree, n_features: int) -> tuple[list[int], list[int]]:
    """Depth-first internal-node words and leaf values of one sklearn tree."""
    left, right, feat = tree.children_left, tree.children_right, tree.feature
    thr, value = tree.threshold, tree.value
    if value.shape[1] != 1 or value.shape[2] != 2:
        raise CodegenError(f"expected a binary single-output tree, got values {value.shape}")
    words: list[int] = []
    leaves: list[int] = []

    def emit(node: int) -> int:
        """Lay out the subtree at node; returns its internal-node count (recursion depth
        is the tree depth, which the profiles bound)."""
        node = _reachable(tree, node)
        if left[node] < 0:
            leaves.append(leaf_value(float(value[node, 0, 1])))
            return 0
        f = int(feat[node])
        if not 0 <= f < n_features:
            raise CodegenError(f"node {node} splits on feature {f} of {n_features}")
        here = len(words)
        words.append(0)
        k = emit(int(left[node]))
        if k > fw.MAX_LEFT:
            raise CodegenError(f"a left subtree of {k} internal nodes exceeds the format's "
                               f"{fw.MAX_LEFT} (trees deeper than 9)")
        r = emit(int(right[node]))
        t = int(np.floor(float(thr[node])))  # x <= thr  <=>  x <= floor(thr) for integer x
        words[here] = ((f << fw.FEAT_SHIFT) | (k << fw.LEFT_SHIFT) | t
                       | (fw.RIGHT_LEAF if r == 0 else 0))
        return 1 + k + r

    emit(0)
    if len(words) > 0xFFFF:
        raise CodegenError(f"a tree of {len(words)} internal nodes exceeds the format's 65535")
    return words, leaves


def from_sklearn(model: RandomForestClassifier) -> CompactForest:
    n_features = int(model.n_features_in_)
    if n_features > fw.MAX_FEATURES:
        raise CodegenError(f"the compact format takes at most {fw.MAX_FEATURES} features, "
                           f"got {n_features}")
    if len(model.estimators_) > fw.MAX_TREES:
        raise CodegenError(f"the compact format takes at most {fw.MAX_TREES} trees, got "
                           f"{len(model.estimators_)}")
    roots, words, leaves = [], [], []
    for est in model.estimators_:
        w, lv = _tree(est.tree_, n_features)
        roots.append(len(words))
        words += w
        leaves += lv
    roots.append(len(words))
    return CompactForest(n_features, np.asarray(roots, np.uint32),
                         np.asarray(words, np.uint32), np.asarray(leaves, np.int64))


def to_bytes(cf: CompactForest) -> bytes:
    head = struct.pack(fw.HEADER, fw.MAGIC, fw.VERSION, cf.n_features, cf.n_trees,
                       cf.n_internal, fw.SCALE_SHIFT, 0, 0)
    leaves = cf.leaves.astype("<u4").view(np.uint8).reshape(-1, 4)[:, :fw.LEAF_BYTES]
    return b"".join([head, cf.roots.astype("<u4").tobytes(), cf.nodes.astype("<u4").tobytes(),
                     leaves.tobytes()])


def check_range(X: np.ndarray, what: str = "X") -> None:
    """The layout decides exactly like sklearn for features in 0..FEATURE_MAX only."""
    X = np.asarray(X)
    if len(X) and (X.min() < 0 or X.max() > FEATURE_MAX):
        raise CodegenError(f"{what} holds features outside 0..{FEATURE_MAX}, which the "
                           "compact forest does not decide like scikit-learn")


def accumulate(cf: CompactForest, X: np.ndarray) -> np.ndarray:
    """What core.forest.Forest.accumulate gives for every row of X (int64)."""
    X = np.asarray(X).astype(np.int64)
    check_range(X)
    rows = np.arange(len(X))
    nodes = cf.nodes.astype(np.int64)
    acc = np.zeros(len(X), np.int64)
    for t in range(cf.n_trees):
        start, end = int(cf.roots[t]), int(cf.roots[t + 1])
        i = np.full(len(X), start)
        lf = np.full(len(X), start + t)
        live = np.full(len(X), start < end)
        while live.any():
            w = nodes[np.where(live, i, 0)] if len(nodes) else np.zeros(len(X), np.int64)
            k = (w >> fw.LEFT_SHIFT) & fw.LEFT_MASK
            go_left = X[rows, w >> fw.FEAT_SHIFT] <= (w & fw.THRESHOLD_MASK)
            stop = np.where(go_left, k == 0, (w & fw.RIGHT_LEAF) != 0)
            lf = np.where(live & ~go_left, lf + k + 1, lf)
            i = np.where(live & ~stop, np.where(go_left, i + 1, i + k + 1), i)
            live = live & ~stop
        acc += cf.leaves[lf]
    return acc


def permille(cf: CompactForest, X: np.ndarray) -> np.ndarray:
    """core.forest's permille for every row: round(1000 acc / D), half up (exact ints)."""
    acc = accumulate(cf, X)
    return (2 * fw.Q * acc + cf.denom) // (2 * cf.denom)


def predict_proba(cf: CompactForest, X: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """The device's [(D - acc) / D, acc / D]; dtype=np.float32 as on a single-precision port
    (both ints rounded to float32, then one float32 division, as MicroPython does)."""
    acc = accumulate(cf, X)
    d = dtype(cf.denom)
    return np.stack([(cf.denom - acc).astype(dtype) / d, acc.astype(dtype) / d], axis=1)


def check_exact(model: RandomForestClassifier, cf: CompactForest, X: np.ndarray) -> dict:
    """Decisions and probabilities of the compact forest against sklearn on X, in double
    and in single precision. Returns the counts; `ok` says all agree."""
    X = np.asarray(X)
    want = model.predict(X)
    Q = model.predict_proba(X)
    P = predict_proba(cf, X)
    P32 = predict_proba(cf, X, np.float32)
    dec = model.classes_[np.argmax(P, axis=1)]
    dec32 = model.classes_[np.argmax(P32, axis=1)]
    err = float(np.max(np.abs(P - Q))) if len(X) else 0.0
    out = {
        "rows": len(X),
        "max_abs_error": err,
        "decision_mismatches": int(np.sum(dec != want)),
        "float32_decision_mismatches": int(np.sum(dec32 != want)),
    }
    out["ok"] = (err <= TOLERANCE and out["decision_mismatches"] == 0
                 and out["float32_decision_mismatches"] == 0)
    return out
