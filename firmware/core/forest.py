"""Compact random forest: flat arrays loaded from `forest.bin`, walked per inference.

The same trees as m2cgen's code, in a form that fits the small boards: only the internal
nodes are stored, one 32-bit word each, plus 3 bytes per leaf (m2cgen's bytecode holds
~30 B per node). The walk allocates nothing; it runs in viper where the image carries
`core/forest_viper` for the board's architecture, else in bytecode, same integers either way.

Node word (every value < 2**30, a small int on the 32-bit port, so no boxing):
    bits  0..15  threshold t: x <= t goes left
    bits 16..23  K, the internal nodes in the left subtree (0: the left child is a leaf)
    bit  24      the right child is a leaf
    bits 25..29  feature index
Features are integers in 0..65535 (both EMG modes), so sklearn's `x <= thr` (thr a
multiple of 0.5) is exactly `x <= floor(thr)`; a split no such feature can reach one side
of is replaced by the other side at export, so every threshold fits 16 bits.

Each tree's internal nodes are stored depth-first (the left child of node i, if internal,
is i + 1; the right one is i + 1 + K) and so are its leaves: a tree with I internal nodes
has I + 1 leaves, so tree t's leaves start at leaf roots[t] + t, and going right skips
the K + 1 leaves of the left subtree. A tree with no internal node is a single leaf.
The structure is checked at load, so a walk always ends on a leaf of its own tree, even
in viper where nothing is bounds-checked.

Leaf values: P(class 1) * SCALE, 21 bits, 3 bytes little-endian. The forest sums its n
leaf values exactly (integers) into acc, D = n * SCALE:
    score(x)    [(D - acc) / D, acc / D]: one correctly rounded division, bit-identical
                under CPython and MicroPython, within 2**-21 of scikit-learn's;
    permille(x) round(1000 * acc / D) in integers (half up): the control path's p_open,
                no float made.

File (little-endian): header HEADER, then roots (u32 x n_trees + 1, the last one
n_internal), nodes (u32 x n_internal), leaves (3 bytes x (n_internal + n_trees)).

In RAM, `words` (u32) holds all of the model but its leaves, which stay a bytearray:
    [n_trees, nodes_at, xs_at, n_features | roots | nodes | xs (the viper walk's int32
    copy of the features, n_features words)]
`roots` and `nodes` are views into it. With viper a frame is one call of the features
alone, from bytecode straight into native code (core.forest_viper.walker, made once by
Forest.permille_of): a six-argument walk with a permille call after it, behind two
bytecode calls, cost more than the walk itself on 30 trees.
"""
import struct
import sys
from array import array

from micropython import const

MAGIC = b"ORF2"
VERSION = const(2)
HEADER = "<4sBBHIBBH"  # magic, version, n_features, n_trees, n_internal, scale shift,
HEADER_LEN = const(16)  # reserved, reserved
SCALE_SHIFT = const(20)
SCALE = const(1048576)  # 1 << SCALE_SHIFT
THRESHOLD_MASK = const(0xFFFF)
LEFT_SHIFT = const(16)
LEFT_MASK = const(0xFF)
RIGHT_LEAF = const(0x1000000)  # 1 << 24
FEAT_SHIFT = const(25)
FEATURE_MAX = const(65535)
MAX_LEFT = const(255)
MAX_TREES = const(1023)  # n * SCALE stays below 2**30
MAX_FEATURES = const(32)
LEAF_BYTES = const(3)
Q = const(1000)
W_TREES = const(0)  # the layout of Forest.words (core.forest_viper repeats it)
W_NODES = const(1)
W_XS = const(2)
W_FEATURES = const(3)
ROOTS_AT = const(4)

_MP = sys.implementation.name == "micropython"


try:  # the viper walk where the image has it, at module level: no function object kept
    if not _MP:
        raise ImportError("CPython has no viper: its walk would not run")
    from core.forest_viper import walker as _walker
except Exception:  # not in this image, or native code for another architecture
    _walker = None  # type: ignore[assignment]


class ForestError(Exception):
    pass


# heap-locked in tests/mp/forest_cases.py
def walk(nodes, leaves, roots, x, n_trees):
    """Sum of the leaf values the trees reach for features x (pure Python)."""
    acc = 0
    for t in range(n_trees):
        i = roots[t]
        end = roots[t + 1]
        lf = i + t
        while i < end:
            w = nodes[i]
            k = (w >> LEFT_SHIFT) & LEFT_MASK
            if x[w >> FEAT_SHIFT] <= (w & THRESHOLD_MASK):
                if k == 0:
                    break
                i += 1
            else:
                lf += k + 1
                if w & RIGHT_LEAF:
                    break
                i += k + 1
        j = LEAF_BYTES * lf
        acc += leaves[j] | (leaves[j + 1] << 8) | (leaves[j + 2] << 16)
    return acc


# heap-locked in tests/mp/forest_cases.py
def permille(acc, n_trees):
    """round(1000 * acc / (n_trees * SCALE)), half up, without an integer wider than 31
    bits (1000 * acc is not: 30 trees reach 3e10). With acc = ah * SCALE + al and
    1000 * al = m * SCALE + r: 1000 * acc / D = (U + r / SCALE) / n, U = 1000 * ah + m,
    so the answer is (V + f) // 2n with V = 2U + n and f = r / 2**19 in [0, 2): V // 2n,
    plus one where V % 2n = 2n - 1 and f >= 1."""
    t = (acc & (SCALE - 1)) * Q
    v = 2 * (Q * (acc >> SCALE_SHIFT) + (t >> SCALE_SHIFT)) + n_trees
    n2 = 2 * n_trees
    q = v // n2
    if v % n2 == n2 - 1 and (t & (SCALE - 1)) >= SCALE >> 1:
        q += 1
    return q


def _words(n):
    """A zeroed array("I") of n words."""
    if _MP:  # preallocated from the length, no temporary
        a = array("I", range(n))
        for i in range(n):
            a[i] = 0
        return a
    return array("I", bytes(4 * n))


class Forest:
    def __init__(self, path, fast=True):
        with open(path, "rb") as f:
            head = f.read(HEADER_LEN)
            if len(head) != HEADER_LEN:
                raise ForestError("forest file truncated")
            magic, version, nf, nt, ni, sshift, _, _ = struct.unpack(HEADER, head)
            if magic != MAGIC or version != VERSION:
                raise ForestError("not a forest file (version %r)" % (version,))
            if sshift != SCALE_SHIFT:
                raise ForestError("unsupported forest encoding")
            if not (0 < nf <= MAX_FEATURES and 0 < nt <= MAX_TREES):
                raise ForestError("forest header out of range")
            # the header's counts must be the file's size before anything is allocated
            # from them (a 1e9-node header on an 80-byte file)
            want = HEADER_LEN + 4 * (nt + 1 + ni) + LEAF_BYTES * (ni + nt)
            size = f.seek(0, 2)
            if size != want:
                raise ForestError("forest file is %d bytes, its header says %d" % (size, want))
            f.seek(HEADER_LEN)
            nodes_at = ROOTS_AT + nt + 1
            xs_at = nodes_at + ni
            words = _words(xs_at + nf)
            view = memoryview(words)
            if f.readinto(view[ROOTS_AT:xs_at]) != 4 * (xs_at - ROOTS_AT):  # roots, nodes
                raise ForestError("forest file truncated")
            if not _MP and sys.byteorder != "little":
                words.byteswap()
            self.leaves = bytearray(LEAF_BYTES * (ni + nt))
            if f.readinto(self.leaves) != len(self.leaves):
                raise ForestError("forest file truncated")
            if f.read(1):
                raise ForestError("forest file too long")
        words[W_TREES] = nt
        words[W_NODES] = nodes_at
        words[W_XS] = xs_at
        words[W_FEATURES] = nf
        # as few attributes as will do: each one is a slot in the instance's map (model RAM)
        self.words = words
        self.roots = view[ROOTS_AT:nodes_at]
        self.nodes = view[nodes_at:xs_at]
        self.n_features = nf
        self.n_trees = nt
        self.n_internal = ni
        self._check()
        self.fast = bool(fast and _walker is not None)
        self._vote = _walker(words, self.leaves, 0) if self.fast else None  # acc of x

    def _check(self):
        """Every walk must end on a leaf of its own tree: each tree's words must describe
        exactly its internal nodes (K and the right-leaf bit agree with the layout), and
        every leaf value lies in 0..SCALE."""
        roots, nodes = self.roots, self.nodes
        nf, nt = self.n_features, self.n_trees
        if roots[0] != 0 or roots[nt] != self.n_internal:
            raise ForestError("tree roots do not span the nodes")
        for t in range(nt):
            start, end = roots[t], roots[t + 1]
            if end < start or end > self.n_internal:
                raise ForestError("tree %d has negative size or ends past the nodes" % t)
            if end - start > 0xFFFF or start < end and not _tree_ok(nodes, start, end, nf):
                raise ForestError("tree %d is malformed" % t)
        lv = self.leaves
        for j in range(0, len(lv), LEAF_BYTES):
            if lv[j] | (lv[j + 1] << 8) | (lv[j + 2] << 16) > SCALE:
                raise ForestError("leaf %d out of range" % (j // LEAF_BYTES))

    # heap-locked in tests/mp/forest_cases.py
    def accumulate(self, x):
        """Integer vote of the trees for class 1, in units of 1/SCALE (0..n*SCALE)."""
        vote = self._vote
        if vote is not None:  # the viper walk is there
            return vote(x)
        return walk(self.nodes, self.leaves, self.roots, x, self.n_trees)

    # heap-locked in tests/mp/forest_cases.py
    def permille(self, x):
        """P(class 1) in permille, rounded half up, from integers only."""
        return permille(self.accumulate(x), self.n_trees)

    def permille_of(self, cls):
        """The per-frame classifier for core.intent.Classifier, made once: a function of
        the features giving P(class cls) in permille, always in 0..Q (every leaf is
        checked at load to be at most SCALE), allocating nothing. With viper it is the
        walk itself, one native call per frame (tests/mp/alloc_cases.py)."""
        if self.fast:
            return _walker(self.words, self.leaves, 2 - cls)  # mode 1: class 1, 2: class 0
        pm = self.permille
        return pm if cls == 1 else (lambda x: Q - pm(x))

    def score(self, x):
        """[P(class 0), P(class 1)] for the integer features x (floats, in a new list: not
        for the control path, which uses permille)."""
        acc = self.accumulate(x)
        d = self.n_trees * SCALE
        return [(d - acc) / d, acc / d]

    __call__ = score  # a Forest is its own score function (modelpkg.load)


def _tree_ok(nodes, start, end, nf):
    """Whether nodes[start:end] is one tree in the layout: from the last node back, each
    subtree's size S(j) = 1 + K + S(right) must keep its left subtree (S(j + 1) = K) and
    right subtree inside the tree, and the root's must be the whole tree."""
    size = array("H", bytes(2 * (end - start)))  # one tree: at most 65535 nodes (export)
    for j in range(end - 1, start - 1, -1):
        w = nodes[j]
        k = (w >> LEFT_SHIFT) & LEFT_MASK
        if (w >> FEAT_SHIFT) >= nf or j + k >= end:
            return False
        if k and size[j + 1 - start] != k:
            return False
        s = 1 + k
        if not w & RIGHT_LEAF:
            r = j + 1 + k
            if r >= end:
                return False
            s += size[r - start]
        if j + s > end:
            return False
        size[j - start] = s
    return size[0] == end - start


def load(path, fast=True):
    return Forest(path, fast)
