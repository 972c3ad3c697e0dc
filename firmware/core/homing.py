"""Homing: find the extended end stop, where the tendon is slack and the hand free.

At power-on the encoder counts from wherever the tendon was (after a power cut with the
hand held open, that is not home), and after the clutch was opened it no longer knows
where the spool is. Homing engages the clutch and drives the tendon out (the release
direction, never a retraction) at `home_duty` until the encoder has not moved for
`home_still_ms` (the end stop) or `home_timeout_ms` passed; the caller zeroes the encoder
there and tares the load cell on the slack tendon.

It is also the encoder's first test: driven outwards, the count must never grow. If it
grows by `encoder_wrong_mm`, the encoder is wired or counting reversed (ENCODER, latched).
"""
from micropython import const

from core.clock import age

_STILL_COUNTS = const(1)  # jitter of a resting quadrature count


class Homing:
    def __init__(self, cfg, counts_per_mm):
        self.duty = cfg["home_duty"]
        self.still_us = cfg["home_still_ms"] * 1000
        self.timeout_us = cfg["home_timeout_ms"] * 1000
        self.wrong = cfg["encoder_wrong_mm"] * counts_per_mm  # counts (only compared)
        self.running = False
        self.late = False
        self.reversed = False
        self.travel = 0  # counts moved outwards
        self._start = 0
        self._last = 0
        self._t = 0
        self._still = 0

    def begin(self, counts):
        self.running = True
        self.late = False
        self.reversed = False
        self.travel = 0
        self._start = counts
        self._last = counts
        self._t = 0
        self._still = 0

    # heap-locked in tests/mp/alloc_cases.py
    def step(self, dt, counts):
        """Duty for this period; `running` goes False when homing ended (zero here)."""
        self._t = age(self._t, dt)
        if counts - self._start > self.wrong:
            self.reversed = True
            self.running = False
            return 0
        if counts - self._last > _STILL_COUNTS or self._last - counts > _STILL_COUNTS:
            self._last = counts
            self._still = 0
        else:
            self._still = age(self._still, dt)
        self.travel = self._start - counts
        still = self._still >= self.still_us
        self.late = not still and self._t >= self.timeout_us
        if still or self.late:
            self.running = False
            return 0
        return -self.duty
