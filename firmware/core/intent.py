"""Intent: classifier, causal median filter, dual thresholds (paper, IV-A and IV-B).

    p_t^O = CLAS(psi_t),                       p_t^C = 1 - p_t^O
    p^_T^O = MEDIAN(p_t^O), t in window        p^_T^C = MEDIAN(p_t^C) = 1 - p^_T^O
    OPEN  if p^_T^O >= L_O
    CLOSE if p^_T^C >= L_C
    else keep the previous command.

Probabilities are integers in permille (Q) so the filter never allocates floats. The
median of complements equals the complement of the median for any window length, so
p^C is derived, not filtered twice; medians are kept doubled (the sum of the two middle
values for an even window) so that identity stays exact in integers.
"""
from array import array

from micropython import const

Q = const(1000)
CLOSE = const(0)
OPEN = const(1)


class MedianFilter:
    """Median of the last `size` values, O(size) per push, no allocation."""

    def __init__(self, size):
        if size < 1:
            raise ValueError("median window must hold at least one frame")
        self.size = size
        self._ring = array("H", [0] * size)
        self._sorted = array("H", [0] * size)
        self.reset()

    def reset(self):
        self._count = 0
        self._head = 0

    def full(self):
        return self._count == self.size

    # heap-locked in tests/mp/alloc_cases.py
    def push(self, value):
        s = self._sorted
        n = self._count
        if n == self.size:
            old = self._ring[self._head]
            i = 0
            while s[i] != old:
                i += 1
            while i < n - 1:
                s[i] = s[i + 1]
                i += 1
            n -= 1
        i = n
        while i > 0 and s[i - 1] > value:
            s[i] = s[i - 1]
            i -= 1
        s[i] = value
        self._count = n + 1
        self._ring[self._head] = value
        self._head = (self._head + 1) % self.size

    def median2(self):
        """Twice the median (exact in integers for even and odd counts)."""
        n = self._count
        if n == 0:
            return 0
        s = self._sorted
        if n & 1:
            return 2 * s[n // 2]
        return s[n // 2 - 1] + s[n // 2]


class Thresholds:
    """Dual thresholds with hold. When both fire (L_O + L_C <= 1), CLOSE wins: the
    device must never hold the hand open against an ambiguous user."""

    def __init__(self, l_open, l_close):
        for v in (l_open, l_close):
            if not 0 <= v <= Q:
                raise ValueError("thresholds are permille in 0..1000")
        self.l_open = l_open
        self.l_close = l_close

    # heap-locked in tests/mp/alloc_cases.py
    def decide(self, p_open2, previous):
        """p_open2 is twice the filtered p_open (MedianFilter.median2)."""
        if 2 * Q - p_open2 >= 2 * self.l_close:
            return CLOSE
        if p_open2 >= 2 * self.l_open:
            return OPEN
        return previous


class Classifier:
    """Adapter over a generated model: `score(features)` returns class probabilities.

    A backend that has `permille_of(cls)` (the compact forest) hands over its own
    function of the features giving P(cls) in permille, always in 0..Q, and that function
    is p_open: one call per frame from Intent.step to the viper walk, integers only, so a
    frame allocates nothing (a float is a heap object on the ESP32's port). One with
    `permille(features)` (P(class 1) in permille: the native module) is asked that
    instead of score and clamped here; m2cgen's score makes floats."""

    def __init__(self, score, open_index):
        self._score = score
        self._open = open_index
        self._permille = getattr(score, "permille", None)
        permille_of = getattr(score, "permille_of", None)
        # p_open(features): P(OPEN) in permille, 0..Q
        self.p_open = self._clamped if permille_of is None else permille_of(open_index)

    # heap-locked in tests/mp/alloc_cases.py (permille backends)
    def _clamped(self, features):
        pm = self._permille
        if pm is not None:
            q = pm(features)
            if self._open == 0:
                q = Q - q
        else:
            q = int(self._score(features)[self._open] * Q + 0.5)
        return 0 if q < 0 else (Q if q > Q else q)


class Intent:
    """Classifier -> median filter -> thresholds, one step per feature frame.

    Until the window is full the command stays CLOSE: no decision from half a window.
    """

    def __init__(self, classifier, window, l_open, l_close):
        self.classifier = classifier
        self.filter = MedianFilter(window)
        self.thresholds = Thresholds(l_open, l_close)
        self.reset()

    def reset(self):
        self.filter.reset()
        self.command = CLOSE
        self.p_open = 0
        self.p_open2 = 0

    # heap-locked in tests/mp/alloc_cases.py (permille backends)
    def step(self, features):
        self.p_open = self.classifier.p_open(features)
        return self.step_p(self.p_open)

    def step_p(self, p_open):
        f = self.filter
        f.push(p_open)
        self.p_open2 = f.median2()
        if f.full():
            self.command = self.thresholds.decide(self.p_open2, self.command)
        return self.command


def window_frames(window_s, rate_hz):
    n = int(window_s * rate_hz + 0.5)
    return n if n > 0 else 1
