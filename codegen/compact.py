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


@dataclass(frozen=True)
class CompactForest:
    n_features: int
    roots: np.ndarray  # uint32, first node of each tree
    nodes: np.ndarray  # uint32 node words
    right: np.ndarray  # uint16 offset of the right child (0 for a leaf)

    @property
    def n_trees(self) -> int:
        return len(self.roots)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def denom(self) -> int:
        return self.n_trees * fw.SCALE

    def array_bytes(self) -> int:
        return 4 * self.n_trees + 6 * self.n_nodes


def _threshold_word(feature: int, threshold: float) -> int:
    t = int(np.floor(threshold))  # x <= t  <=>  x <= floor(t) for integer x
    t = min(max(t, -fw.BIAS), fw.BIAS - 1)  # beyond the feature range: same decisions
    return (feature << fw.FEAT_SHIFT) | (t + fw.BIAS)


def leaf_value(p1: float) -> int:
    return int(np.rint(p1 * fw.SCALE))


def _tree(tree, n_features: int) -> tuple[list[int], list[int]]:
    """Depth-first words and right offsets of one sklearn tree."""
    left, right, feat = tree.children_left, tree.children_right, tree.feature
    thr, value = tree.threshold, tree.value
    if value.shape[1] != 1 or value.shape[2] != 2:
        raise CodegenError(f"expected a binary single-output tree, got values {value.shape}")
    words: list[int] = []
    offs: list[int] = []
    stack = [0]
    fixups: dict[int, int] = {}  # sklearn right-child id -> index of its parent word
    while stack:
        node = stack.pop()
        here = len(words)
        if node in fixups:
            parent = fixups.pop(node)
            offs[parent] = here - parent
        if left[node] < 0:
            words.append((fw.LEAF << fw.FEAT_SHIFT) | leaf_value(float(value[node, 0, 1])))
            offs.append(0)
            continue
        f = int(feat[node])
        if not 0 <= f < n_features:
            raise CodegenError(f"node {node} splits on feature {f} of {n_features}")
        words.append(_threshold_word(f, float(thr[node])))
        offs.append(0)
        fixups[int(right[node])] = here
        stack.append(int(right[node]))
        stack.append(int(left[node]))  # popped first: the left subtree follows its parent
    if len(words) > 0xFFFF:
        raise CodegenError(f"a tree of {len(words)} nodes exceeds the 65535-node format limit")
    return words, offs


def from_sklearn(model: RandomForestClassifier) -> CompactForest:
    n_features = int(model.n_features_in_)
    if n_features > fw.MAX_FEATURES:
        raise CodegenError(f"the compact format takes at most {fw.MAX_FEATURES} features, "
                           f"got {n_features}")
    if len(model.estimators_) > fw.MAX_TREES:
        raise CodegenError(f"the compact format takes at most {fw.MAX_TREES} trees, got "
                           f"{len(model.estimators_)}")
    roots, words, offs = [], [], []
    for est in model.estimators_:
        w, o = _tree(est.tree_, n_features)
        roots.append(len(words))
        words += w
        offs += o
    return CompactForest(n_features, np.asarray(roots, np.uint32),
                         np.asarray(words, np.uint32), np.asarray(offs, np.uint16))


def to_bytes(cf: CompactForest) -> bytes:
    head = struct.pack(fw.HEADER, fw.MAGIC, fw.VERSION, cf.n_features, cf.n_trees,
                       cf.n_nodes, fw.SCALE_SHIFT, fw.FEAT_SHIFT, 0)
    return b"".join([head, cf.roots.astype("<u4").tobytes(), cf.nodes.astype("<u4").tobytes(),
                     cf.right.astype("<u2").tobytes()])


def accumulate(cf: CompactForest, X: np.ndarray) -> np.ndarray:
    """What core.forest.Forest.accumulate gives for every row of X (int64)."""
    X = np.asarray(X)
    xb = X.astype(np.int64) + fw.BIAS
    rows = np.arange(len(X))
    nodes = cf.nodes.astype(np.int64)
    right = cf.right.astype(np.int64)
    acc = np.zeros(len(X), np.int64)
    for root in cf.roots.astype(np.int64):
        i = np.full(len(X), root)
        w = nodes[i]
        while True:
            inner = (w >> fw.FEAT_SHIFT) != fw.LEAF
            if not inner.any():
                break
            f = np.where(inner, w >> fw.FEAT_SHIFT, 0)
            go_left = xb[rows, f] <= (w & fw.VALUE_MASK)
            i = np.where(inner, np.where(go_left, i + 1, i + right[i]), i)
            w = nodes[i]
        acc += w & fw.VALUE_MASK
    return acc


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
