"""core.features.RawTD through core.features_viper: the same frames as the bytecode loop on
random raw streams (extreme int8 values, deadband edges, calibrated samples, window wrap),
nothing allocated per push with the heap locked. Runs under CPython (bytecode only) and
MicroPython, with and without native code (tests/test_core_cases.py BYTECODE_MODULES)."""
import sys
from array import array

import micropython
from fakeboard import LCG

from core import features
from core.features import RawTD


def _native():
    """True where core.features must have picked core.features_viper up."""
    if sys.implementation.name != "micropython":
        assert features._td_fast is None and features._frame_fast is None
        return False
    try:
        __import__("core.features_viper")
    except ImportError:
        assert features._td_fast is None and features._frame_fast is None
        return False  # an image without native code
    assert features._td_fast is not None and features._frame_fast is not None
    return True


def _bytecode(run):
    """run() with core.features' viper helpers swapped for the bytecode loop."""
    keep = features._td_fast, features._frame_fast
    features._td_fast = features._frame_fast = None
    try:
        return run()
    finally:
        features._td_fast, features._frame_fast = keep


class _Stream:
    """Samples of 8 channels in lo..hi into one reused array("l"), biased to the extremes
    and to steps of the deadband's size (the ZC / SSC thresholds' edges)."""

    def __init__(self, seed, lo, hi, deadband):
        self.rng = LCG(seed)
        self.lo, self.hi, self.deadband = lo, hi, deadband
        self.s = array("l", [0] * 8)

    def next(self):
        rng, lo, hi, s = self.rng, self.lo, self.hi, self.s
        for c in range(8):
            k = rng.next(6)
            if k == 0:
                v = lo if rng.next(2) else hi
            elif k == 1:
                v = 0
            elif k == 2:  # a step of deadband - 1, deadband or deadband + 1, either sign
                v = s[c] + (self.deadband - 1 + rng.next(3)) * (1 if rng.next(2) else -1)
                v = lo if v < lo else (hi if v > hi else v)
            else:
                v = lo + rng.next(hi - lo + 1)
            s[c] = v
        return s


def _stream(seed, n, lo, hi, deadband):
    src = _Stream(seed, lo, hi, deadband)
    return [array("l", src.next()) for _ in range(n)]


def _frames(td, samples):
    td.reset()
    got = []
    for i, s in enumerate(samples):
        if td.push(s):
            got.append((i, list(td.frame)))
    return got


def test_viper_td_equals_bytecode_td_on_random_raw_streams():
    _native()
    cases = 0
    for seed, (window, deadband, step, lo, hi) in enumerate((
        (4, 0, 4, -128, 127), (4, 2, 4, -128, 127), (24, 2, 4, -128, 127),
        (24, 5, 8, -128, 127), (40, 64, 12, -128, 127), (255, 1, 64, -128, 127),
        (7, 3, 4, -3, 3), (24, 2, 4, -65535, 65535), (13, 2, 16, -40000, 40000),
    )):
        src = _Stream(seed + 1, lo, hi, deadband)
        td = RawTD(window, deadband, step)
        ref = RawTD(window, deadband, step)
        emitted = 0
        for i in range(3 * window + 37):  # wraps the rings
            s = src.next()
            a = td.push(s)
            b = _bytecode(lambda: ref.push(s))  # noqa: B023
            assert a == b, (window, deadband, step, lo, hi, i)
            if a:
                emitted += 1
                assert list(td.frame) == list(ref.frame), (window, deadband, step, i)
            assert list(td._sums) == list(ref._sums), (window, deadband, step, i)
            assert list(td._prev) == list(ref._prev), (window, deadband, step, i)
        assert td._abs == ref._abs and td._dif == ref._dif and td._flags == ref._flags
        assert emitted > 3
        cases += 1
    assert cases == 9


def test_viper_td_and_lists_share_one_state():
    # a list sample takes the bytecode loop, an array the viper one: one ring either way
    samples = _stream(99, 90, -128, 127, 2)
    mixed = RawTD(24, 2)
    plain = RawTD(24, 2)
    for i, s in enumerate(samples):
        a = mixed.push(list(s) if i % 3 else s)
        b = _bytecode(lambda: plain.push(s))  # noqa: B023
        assert a == b and list(mixed.frame) == list(plain.frame), i


def test_viper_td_push_allocates_nothing():
    td = RawTD(24, 2)
    samples = _stream(7, 64, -128, 127, 2)
    ref = RawTD(24, 2)
    want = _bytecode(lambda: _frames(ref, samples))
    td.reset()
    push = td.push
    n = len(samples)
    emitted = array("b", [0] * n)
    micropython.heap_lock()
    try:
        for i in range(n):
            emitted[i] = 1 if push(samples[i]) else 0
    finally:
        micropython.heap_unlock()
    assert [i for i in range(n) if emitted[i]] == [w[0] for w in want]
    assert list(td.frame) == want[-1][1]
