"""core.forest, the compact model's walker: the same cases under CPython and MicroPython.

Forests are built here by hand (no sklearn on the device): random trees over integer
thresholds, written in the forest.bin layout, checked against a recursive reference that
applies sklearn's rule `x <= t`. Under MicroPython the viper walk runs as well and must
give the same integers, without allocating.
"""
import gc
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
    t = rng.next(601)
    return (rng.next(nf), t, _tree(rng, depth - 1, nf), _tree(rng, depth - 1, nf))


def _emit(node, words, leaves):
    """Depth-first: internal words (K, right-leaf bit) and leaf values; returns the
    subtree's internal-node count."""
    if node[0] == "leaf":
        leaves.append(node[1])
        return 0
    f, t, lo, hi = node
    here = len(words)
    words.append(0)
    k = _emit(lo, words, leaves)
    r = _emit(hi, words, leaves)
    words[here] = ((f << forest.FEAT_SHIFT) | (k << forest.LEFT_SHIFT) | t
                   | (forest.RIGHT_LEAF if r == 0 else 0))
    return 1 + k + r


def _write(path, trees, nf, tail=b"", header=None):
    words, leaves, roots = [], [], []
    for tr in trees:
        roots.append(len(words))
        _emit(tr, words, leaves)
    roots.append(len(words))
    head = header or struct.pack(forest.HEADER, forest.MAGIC, forest.VERSION, nf, len(trees),
                                 len(words), forest.SCALE_SHIFT, 0, 0)
    with open(path, "wb") as f:
        f.write(head)
        f.write(struct.pack("<%dI" % len(roots), *roots))
        f.write(struct.pack("<%dI" % len(words), *words))
        for v in leaves:
            f.write(struct.pack("<I", v)[:3])
        f.write(tail)
    return words, leaves, roots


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
        x = [rng.next(801) for _ in range(nf)]
        if k % 3 == 0 and thresholds:
            f, t = thresholds[rng.next(len(thresholds))]
            x[f] = t + (k % 2)  # on the threshold (left) or one above it (right)
        out.append(x)
        if k % 50 == 0:  # LCG products are big ints on a 32-bit port: their garbage,
            gc.collect()  # between the rows kept, fragments a small heap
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
        assert f.accumulate([0, 0, 0]) == 0  # both ends of the feature range
        assert f.accumulate([0, 0, forest.FEATURE_MAX]) == forest.SCALE
    top = (0, forest.FEATURE_MAX - 1, ("leaf", 1), ("leaf", 2))
    _write(path, [top], 1)
    for fast in (False, True):
        f = forest.load(path, fast)
        assert f.accumulate([forest.FEATURE_MAX - 1]) == 1
        assert f.accumulate([forest.FEATURE_MAX]) == 2


def test_single_leaf_trees():
    # a bootstrap sample of one class grows a tree with no split at all
    trees = [("leaf", 5), (1, 3, ("leaf", 7), ("leaf", 11)), ("leaf", 13)]
    path = _tmp("single.bin")
    _write(path, trees, 2)
    for fast in (False, True):
        f = forest.load(path, fast)
        assert f.accumulate([0, 3]) == 5 + 7 + 13
        assert f.accumulate([0, 4]) == 5 + 11 + 13


def _permille_ref(acc, n):
    d = n * forest.SCALE
    return (2 * 1000 * acc + d) // (2 * d)  # round half up, exact (bignum is fine here)


def _set_votes(f, acc):
    """The leaves of a forest of single-leaf trees set to sum to acc (each <= SCALE)."""
    n = f.n_trees
    base, extra = acc // n, acc % n
    lv = f.leaves
    for t in range(n):
        v = base + 1 if t < extra else base
        lv[3 * t] = v & 0xFF
        lv[3 * t + 1] = (v >> 8) & 0xFF
        lv[3 * t + 2] = v >> 16


def test_permille_is_exact_rounding():
    """Every rounding boundary k + 0.5 permille, one unit below and above it, for forest
    sizes up to the largest: the votes are set directly in the leaves of single-leaf
    trees, so the integers checked are those the walk itself rounds (viper and bytecode,
    through Forest.permille and the per-frame classifiers core.intent takes)."""
    for n in (1, 2, 3, 7, 10, 30, 100, 1023):
        path = _tmp("votes_%d.bin" % n)
        _write(path, [("leaf", 0)] * n, 1)
        fs = [(f, f.permille_of(1), f.permille_of(0))
              for f in (forest.load(path, False), forest.load(path, True))]
        d = n * forest.SCALE
        for k in range(0, 1000, 37):
            edge = ((2 * k + 1) * d) // 2000
            for acc in (edge - 1, edge, edge + 1, 0, d):
                if 0 <= acc <= d:
                    want = _permille_ref(acc, n)
                    assert forest.permille(acc, n) == want, (n, acc)
                    for f, p1, p0 in fs:
                        _set_votes(f, acc)
                        assert f.accumulate([0]) == acc, (f.fast, n, acc)
                        assert f.permille([0]) == want, (f.fast, n, acc)
                        assert p1([0]) == want and p0([0]) == 1000 - want, (f.fast, n, acc)
    trees, path = _forest(seed=9, n=5)
    for fast in (False, True):
        f = forest.load(path, fast)
        for x in _rows(trees, 2, 60):
            assert f.permille(x) == _permille_ref(f.accumulate(x), 5)
            assert f.permille_of(1)(x) == f.permille(x)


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
        assert forest._walker is not None and f.fast, "viper walk not available"
    else:  # CPython has no viper: the bytecode walk, same integers
        assert forest._walker is None and not f.fast
    assert not forest.load(path, False).fast


def test_accumulate_and_permille_allocate_nothing():
    trees, path = _forest(seed=11)
    rows = _rows(trees, 3, 40)
    for fast in (False, True):
        f = forest.load(path, fast)
        want = [f.accumulate(x) for x in rows]
        want_q = [f.permille(x) for x in rows]
        p1, p0 = f.permille_of(1), f.permille_of(0)  # core.intent's per-frame classifier
        got = [0] * len(rows)
        got_q = [0] * len(rows)
        got_1 = [0] * len(rows)
        got_0 = [0] * len(rows)
        micropython.heap_lock()  # any allocation raises MemoryError (a no-op on CPython)
        try:
            for i in range(len(rows)):
                got[i] = f.accumulate(rows[i])
                got_q[i] = f.permille(rows[i])
                got_1[i] = p1(rows[i])
                got_0[i] = p0(rows[i])
        finally:
            micropython.heap_unlock()
        assert got == want and got_q == want_q and got_1 == want_q
        assert got_0 == [1000 - q for q in want_q]


def test_corrupt_files_refused():
    trees, path = _forest(seed=13, n=2)
    with open(path, "rb") as fh:
        good = fh.read()
    bad = _tmp("bad.bin")
    nt, ni = struct.unpack(forest.HEADER, good[:forest.HEADER_LEN])[3:5]
    cases = [
        good[: len(good) // 2],  # truncated
        good + b"\x00",  # too long
        b"XXXX" + good[4:],  # magic
        good[:forest.HEADER_LEN - 4] + b"\x13" + good[forest.HEADER_LEN - 3:],  # scale
    ]
    nodes_at = forest.HEADER_LEN + 4 * (nt + 1)
    leaves_at = nodes_at + 4 * ni

    def word(i, w):
        return good[:nodes_at + 4 * i] + struct.pack("<I", w) + good[nodes_at + 4 * i + 4:]

    w = struct.unpack("<I", good[nodes_at:nodes_at + 4])[0]
    k = (w >> forest.LEFT_SHIFT) & forest.LEFT_MASK
    cases.append(word(0, (w & ~(forest.LEFT_MASK << forest.LEFT_SHIFT))
                      | (((k + 1) & forest.LEFT_MASK) << forest.LEFT_SHIFT)))  # K too big
    cases.append(word(0, w ^ forest.RIGHT_LEAF))  # right child leaf <-> internal
    cases.append(word(0, (9 << forest.FEAT_SHIFT) | (w & ((1 << forest.FEAT_SHIFT) - 1))))
    cases.append(good[:leaves_at] + struct.pack("<I", forest.SCALE + 1)[:3]
                 + good[leaves_at + 3:])  # a leaf above SCALE
    roots = good[:forest.HEADER_LEN] + struct.pack("<I", 1) + good[forest.HEADER_LEN + 4:]
    cases.append(roots)  # the first tree does not start at node 0
    head = list(struct.unpack(forest.HEADER, good[:forest.HEADER_LEN]))
    head[4] = 10 ** 9  # a billion nodes claimed by a file of a few hundred bytes
    cases.append(struct.pack(forest.HEADER, *head) + good[forest.HEADER_LEN:])
    assert len(cases) == 10
    for blob in cases:
        with open(bad, "wb") as fh:
            fh.write(blob)
        raises(forest.ForestError, forest.load, bad)
    forest.load(path)  # the original still loads
