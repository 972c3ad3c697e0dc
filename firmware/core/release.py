"""The safe state's release (DESIGN.md, docs/safety.md): let the hand close, whatever failed.

The gearbox does not backdrive, so "motor off" can hold the hand open. The release
therefore drives, and has two channels that share nothing but the board:

1. the motor extends the tendon open loop at `release_duty` (no PID, no target: a wrong
   encoder cannot turn it into a retraction) until the encoder says home and the load cell
   says slack, both for `release_confirm_ms`; a sensor whose fault is active is not asked;
2. the clutch: if that confirmation has not come within `release_ms`, or cannot come
   (neither sensor trusted), or the drive is not working (the tendon getting tighter
   instead of slacker: a motor that does not obey, a stuck H-bridge switch; or the encoder
   not moving at all away from home: a jammed gear train), the clutch
   between gearbox and spool is opened and the hand's own flexion tone pays the tendon
   out. The clutch is power-to-engage (README, "What the
   hardware needs"): a power cut, a brown-out, a watchdog reset or a crashed loop open it
   too, with no software at all.

`step` runs once per period in the safe state and allocates nothing: positions in encoder
counts and forces in load-cell counts above the tare (core.safety), its limits converted
once. Bound: the motor is off, or the clutch open, within `release_ms` plus one period of
the safe state starting.
"""
from micropython import const

from core.clock import age

DRIVING = const(0)
RELEASED = const(1)  # confirmed slack and home: motor off
DROPPED = const(2)  # not confirmed in time: clutch opened

HOME_MM = 0.3  # within this of the extended end stop counts as home
_WORSE_N = 5.0  # the tension rose this much under an extending drive ...
_WORSE_US = const(300000)  # ... after this long: the motor is not obeying
_MOVED_MM = 0.5  # an extending drive moves the tendon at least this in _WORSE_US


class Release:
    def __init__(self, cfg, counts_per_mm):
        self.duty = cfg["release_duty"]
        self.limit = cfg["release_ms"] * 1000
        self.confirm = cfg["release_confirm_ms"] * 1000
        self.slack = cfg["slack_n"] * cfg["loadcell_counts_per_n"]  # load-cell counts
        self.home = HOME_MM * counts_per_mm  # encoder counts
        self.worse = int(_WORSE_N * cfg["loadcell_counts_per_n"])  # load-cell counts
        self.moved = int(_MOVED_MM * counts_per_mm)  # encoder counts
        self.state = DRIVING
        self.driven = 0  # us driven so far
        self._ok = 0  # us both trusted sensors agreed the hand is free
        self._f0 = None  # tension when the drive began
        self._x0 = None  # position when the drive began

    def restart(self):
        self.state = DRIVING
        self.driven = 0
        self._ok = 0
        self._f0 = None
        self._x0 = None

    # heap-locked in tests/mp/alloc_cases.py
    def step(self, dt, x, encoder_ok, force, force_ok):
        """The duty for this period (<= 0: never retracts). x: counts from home; force:
        load-cell counts above the tare."""
        if self.state != DRIVING:
            return 0
        self.driven = age(self.driven, dt)
        if force_ok and self._f0 is None:
            self._f0 = force
        if encoder_ok and self._x0 is None:
            self._x0 = x
        stuck = False
        if self.driven >= _WORSE_US:
            stuck = (force_ok and self._f0 is not None and force - self._f0 > self.worse) or (
                encoder_ok and self._x0 is not None and x > self.home
                and self._x0 - x < self.moved)
        if self.driven >= self.limit or stuck:
            self.state = DROPPED
            return 0
        if (encoder_ok or force_ok) and (not encoder_ok or x <= self.home) \
                and (not force_ok or force < self.slack):
            self._ok = age(self._ok, dt)
            if self._ok >= self.confirm:
                self.state = RELEASED
                return 0
            if encoder_ok:
                return 0  # home: no need to press on the end stop while slack is confirmed
        else:
            self._ok = 0
        return -self.duty
