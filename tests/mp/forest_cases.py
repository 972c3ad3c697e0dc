"""core.forest, the compact model's walker: the same cases under CPython and MicroPython.

Forests are built here by hand (no sklearn on the device): random trees over integer
thresholds, written in the forest.bin layout, checked against a recursive reference that
applies sklearn's rule `x <= t`. Under MicroPython the viper walk runs as well and must
give the same integers, without allocating.
"""
import os
import struct

import micropython
from fakeboard import LCG, raises

from core import forest


def _tmp(name):
    base = os.getenv("ORTHO_TMP") or "/tmp/ortho_cases"
    try:
        os.mkdir(base)
    except OSError:
        pass
    return base + "/" + name


def _tree(rng, depth, nf):
    if depth == 0 or rng.next(4) == 0:
        return ("leaf", rng.next(forest.SCALE + 1))
    t = rng.next(601) - 300
    return (rng.next(nf), t, _tree(rng, depth - 1, nf), _tree(rng, depth - 1, nf))


def _emit(node, words, right):
    here = len(words)
    if node[0] == "leaf":
        words.append((forest.LEAF << forest.FEAT_SHIFT) | node[1])
        right.append(0)
        return
    f, t, lo, hi = node
    words.append((f << forest.FEAT_SHIFT) | (t + forest.BIAS))
    right.append(0)
    _emit(lo, words, right)
    right[here] = len(words) - here
    _emit(hi, words, right)


def _write(path, trees, nf, tail=b"", header=None):
    words, right, roots = [], [], []
    for tr in trees:
        roots.append(len(words))
        _emit(tr, words, right)
    head = header or struct.pack(forest.HEADER, forest.MAGIC, forest.VERSION, nf, len(trees),
                                 len(words), forest.SCALE_SHIFT, forest.FEAT_SHIFT, 0)
    with open(path, "wb") as f:
        f.write(head)
        f.write(struct.pack("<%dI" % len(roots), *roots))
        f.write(struct.pack("<%dI" % len(words), *words))
        f.write(struct.pack("<%dH" % len(right), *right))
        f.write(tail)
    return words, right, roots


def _ref(node, x):
    while node[0] != "leaf":
        f, t, lo, hi = node
        node = lo if x[f] <= t else hi
    return node[1]


def _forest(seed=5, n=4, nf=8, depth=6):
    rng = LCG(seed)
    trees = [_tree(rng, depth, nf) for _ in range(n)]
    path = _tmp("cases_%d.bin" % seed)
    _write(path, trees, nf)
    return trees, path


def _rows(trees, seed, count, nf=8):
    """Random rows, every third one sitting exactly on a threshold of some node."""
    rng = LCG(seed)
    thresholds = []

    def collect(node):
        if node[0] != "leaf":
            thresholds.append((node[0], node[1]))
            collect(node[2])
            collect(node[3])
    for tr in trees:
        collect(tr)
    out = []
    for k in range(count):
        x = [rng.next(801) - 400 for _ in range(nf)]
        if k % 3 == 0 and thresholds:
            f, t = thresholds[rng.next(len(thresholds))]
            x[f] = t + (k % 2)  # on the threshold (left) or one above it (right)
        out.append(x)
    return out


def test_walk_matches_reference_rule_x_le_t():
    trees, path = _forest()
    for fast in (False, True):
        f = forest.load(path, fast)
        for x in _rows(trees, 9, 300):
            want = 0
            for tr in trees:
                want += _ref(tr, x)
            assert f.accumulate(x) == want, (fast, x)


def test_threshold_is_inclusive():
    # one split at t = 7: sklearn sends x <= 7.5 left, i.e. x <= 7 for integers
    tree = (2, 7, ("leaf", 0), ("leaf", forest.SCALE))
    path = _tmp("inclusive.bin")
    _write(path, [tree], 3)
    for fast in (False, True):
        f = forest.load(path, fast)
        assert f.accumulate([0, 0, 7]) == 0
        assert f.accumulate([0, 0, 8]) == forest.SCALE
        assert f.accumulate([0, 0, -8388608]) == 0  # the bottom of the feature range
    neg = (0, -3, ("leaf", 1), ("leaf", 2))  # floor(-2.5): x = -3 left, -2 right
    _write(path, [neg], 1)
    f = forest.load(path)
    assert f.accumulate([-3]) == 1 and f.accumulate([-2]) == 2


def test_score_is_one_exact_division():
    trees, path = _forest(seed=7, n=3)
    f = forest.load(path)
    d = 3 * forest.SCALE
    for x in _rows(trees, 4, 50):
        acc = f.accumulate(x)
        p = f.score(x)
        assert p[1] == acc / d and p[0] == (d - acc) / d
        assert 0.0 <= p[1] <= 1.0


def test_viper_walk_is_the_micropython_default():
    _, path = _forest()
    f = forest.load(path)
    if forest._MP:  # the unix port compiles viper from source and runs it
        assert forest._walk_fast is not None and f.fast, "viper walk not available"
    else:  # CPython has no viper: the bytecode walk, same integers
        assert forest._walk_fast is None and not f.fast
    assert not forest.load(path, False).fast


def test_accumulate_allocates_nothing():
    trees, path = _forest(seed=11)
    rows = _rows(trees, 3, 40)
    for fast in (False, True):
        f = forest.load(path, fast)
        want = [f.accumulate(x) for x in rows]
        got = [0] * len(rows)
        micropython.heap_lock()  # any allocation raises MemoryError (a no-op on CPython)
        try:
            for i in range(len(rows)):
                got[i] = f.accumulate(rows[i])
        finally:
            micropython.heap_unlock()
        assert got == want


def test_corrupt_files_refused():
    trees, path = _forest(seed=13, n=2)
    with open(path, "rb") as fh:
        good = fh.read()
    bad = _tmp("bad.bin")
    nn = struct.unpack(forest.HEADER, good[:forest.HEADER_LEN])[4]
    cases = [
        good[: len(good) // 2],  # truncated
        good + b"\x00",  # too long
        b"XXXX" + good[4:],  # magic
        good[:forest.HEADER_LEN - 4] + b"\x13" + good[forest.HEADER_LEN - 3:],  # scale
    ]
    nodes_at = forest.HEADER_LEN + 4 * 2
    right_at = nodes_at + 4 * nn
    # a right offset pointing past the tree, and a feature beyond n_features
    for i in range(nn):
        w = struct.unpack("<I", good[nodes_at + 4 * i:nodes_at + 4 * i + 4])[0]
        if (w >> forest.FEAT_SHIFT) != forest.LEAF:
            cases.append(good[:right_at + 2 * i] + struct.pack("<H", 60000)
                         + good[right_at + 2 * i + 2:])
            w2 = (9 << forest.FEAT_SHIFT) | (w & forest.VALUE_MASK)
            cases.append(good[:nodes_at + 4 * i] + struct.pack("<I", w2)
                         + good[nodes_at + 4 * i + 4:])
            break
    for i in range(nn):  # a leaf above SCALE
        w = struct.unpack("<I", good[nodes_at + 4 * i:nodes_at + 4 * i + 4])[0]
        if (w >> forest.FEAT_SHIFT) == forest.LEAF:
            w2 = (forest.LEAF << forest.FEAT_SHIFT) | (forest.SCALE + 1)
            cases.append(good[:nodes_at + 4 * i] + struct.pack("<I", w2)
                         + good[nodes_at + 4 * i + 4:])
            break
    assert len(cases) == 7
    for blob in cases:
        with open(bad, "wb") as fh:
            fh.write(blob)
        raises(forest.ForestError, forest.load, bad)
    forest.load(path)  # the original still loads
