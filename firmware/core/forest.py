"""Compact random forest: flat arrays loaded from `forest.bin`, walked per inference.

The same trees as m2cgen's code, in a form that fits the small boards: one 32-bit word
and one 16-bit offset per node (m2cgen's bytecode holds ~30 B per node), walked by a loop
that allocates nothing, in plain bytecode everywhere or with the viper emitter where the
image carries `core/forest_viper.mpy` for the board's architecture.

Node word (every value < 2**30, a small int on the 32-bit port, so no boxing):
    bits 24..29  feature index, LEAF (63) for a leaf
    bits  0..23  internal: floor(sklearn threshold) + BIAS;  leaf: P(class 1) * SCALE
Features are integers, so sklearn's `x <= t` (t a multiple of 0.5) is exactly
`x <= floor(t)`; both sides carry BIAS so the compare is unsigned-safe in viper (a ptr32
load zero-extends on 64-bit builds). Features must lie in [-BIAS, BIAS) (both EMG modes
give 0..65535).

Trees are stored depth-first: the left child of node i is i + 1, the right one is
i + right[i]. Every offset points forward inside its tree (checked at load), so a walk
always ends on a leaf of the same tree, even in viper where nothing is bounds-checked.

A forest sums its n leaf values exactly (integers) into acc; it returns
[(D - acc) / D, acc / D] with D = n * SCALE: one correctly rounded division, so CPython
and MicroPython give bit-identical probabilities; within 2**-21 of scikit-learn's.

File (little-endian): header HEADER, then roots (u32 x n_trees), nodes (u32 x n_nodes),
right (u16 x n_nodes).
"""
import struct
import sys
from array import array

from micropython import const

MAGIC = b"ORF1"
VERSION = const(1)
HEADER = "<4sBBHIBBH"  # magic, version, n_features, n_trees, n_nodes, scale shift,
HEADER_LEN = const(16)  # feature shift, reserved
SCALE_SHIFT = const(20)
SCALE = const(1048576)  # 1 << SCALE_SHIFT
FEAT_SHIFT = const(24)
VALUE_MASK = const(0xFFFFFF)
LEAF = const(63)
BIAS = const(8388608)  # 1 << 23
MAX_TREES = const(1023)  # n * SCALE stays below 2**30
MAX_FEATURES = const(63)

_MP = sys.implementation.name == "micropython"



def _viper_walk():
    if not _MP:  # CPython has no viper: its walk would not run
        return None
    try:
        from core.forest_viper import walk as fast
    except Exception:  # not in this image, or native code for another architecture
        return None
    return fast


_walk_fast = _viper_walk()


class ForestError(Exception):
    pass


def walk(nodes, right, roots, xb, n_trees):
    """Sum of the leaf values the trees reach for biased features xb (pure Python)."""
    acc = 0
    for t in range(n_trees):
        i = roots[t]
        w = nodes[i]
        while (w >> FEAT_SHIFT) != LEAF:
            if xb[w >> FEAT_SHIFT] <= (w & VALUE_MASK):
                i += 1
            else:
                i += right[i]
            w = nodes[i]
        acc += w & VALUE_MASK
    return acc


_ITEMSIZE = {"I": 4, "H": 2}


def _zeros(typecode, n):
    if _MP:  # preallocated from the length, no temporary (values wrap, then overwritten)
        return array(typecode, range(n))
    return array(typecode, bytes(n * _ITEMSIZE[typecode]))


def _read_array(f, typecode, n):
    a = _zeros(typecode, n)
    want = n * _ITEMSIZE[typecode]
    if want and f.readinto(a) != want:
        raise ForestError("forest file truncated")
    if not _MP and sys.byteorder != "little":
        a.byteswap()
    return a


class Forest:
    def __init__(self, path, fast=True):
        with open(path, "rb") as f:
            head = f.read(HEADER_LEN)
            if len(head) != HEADER_LEN:
                raise ForestError("forest file truncated")
            magic, version, nf, nt, nn, sshift, fshift, _ = struct.unpack(HEADER, head)
            if magic != MAGIC or version != VERSION:
                raise ForestError("not a forest file (version %r)" % (version,))
            if sshift != SCALE_SHIFT or fshift != FEAT_SHIFT:
                raise ForestError("unsupported forest encoding")
            if not (0 < nf <= MAX_FEATURES and 0 < nt <= MAX_TREES and nt <= nn):
                raise ForestError("forest header out of range")
            self.roots = _read_array(f, "I", nt)
            self.nodes = _read_array(f, "I", nn)
            self.right = _read_array(f, "H", nn)
            if f.read(1):
                raise ForestError("forest file too long")
        self.n_features = nf
        self.n_trees = nt
        self.n_nodes = nn
        self._check()
        self.denom = nt * SCALE
        self.xb = array("i", [0] * nf)
        self.out = [0.0, 0.0]
        viper = _walk_fast
        if fast and viper is not None:
            self._walk = viper
            self.fast = True
        else:
            self._walk = walk
            self.fast = False

    def _check(self):
        """Every walk must end on a leaf of its own tree: offsets forward, in bounds."""
        roots, nodes, right = self.roots, self.nodes, self.right
        nf, nn, nt = self.n_features, self.n_nodes, self.n_trees
        if roots[0] != 0:
            raise ForestError("first tree does not start at node 0")
        for t in range(nt):
            start = roots[t]
            end = roots[t + 1] if t + 1 < nt else nn
            if end <= start:
                raise ForestError("tree %d is empty" % t)
            for i in range(start, end):
                w = nodes[i]
                f = w >> FEAT_SHIFT
                if f == LEAF:
                    if (w & VALUE_MASK) > SCALE:
                        raise ForestError("leaf %d out of range" % i)
                elif f >= nf or i + 1 >= end or right[i] < 2 or i + right[i] >= end:
                    raise ForestError("node %d points outside tree %d" % (i, t))

    def accumulate(self, x):
        """Integer vote of the trees for class 1, in units of 1/SCALE (0..n*SCALE)."""
        xb = self.xb
        for k in range(self.n_features):
            xb[k] = x[k] + BIAS
        return self._walk(self.nodes, self.right, self.roots, xb, self.n_trees)

    def score(self, x):
        """[P(class 0), P(class 1)] for the integer features x.

        The list is reused: read it before the next call."""
        acc = self.accumulate(x)
        out = self.out
        d = self.denom
        out[0] = (d - acc) / d
        out[1] = acc / d
        return out


def load(path, fast=True):
    return Forest(path, fast)
