"""Stroke calibration at boot: how far the tendon may retract for this hand.

With config `calibrate_at_boot`, once the load cell is tared and healthy and before any
mode may drive the tendon, the tendon retracts at a fixed moderate duty (`calib_duty`,
through the safety veto: nothing in the safe state, nothing at the soft force limit)
until the tendon force reaches `calib_force_n` (the hand is open against its own
resistance) or the retraction reaches `calib_max_mm`. The stroke is that position less
MARGIN_MM, kept within MIN_STROKE_MM..calib_max_mm - MARGIN_MM. A fault, the button,
a timeout, no resistance at the travel limit or a stroke below the minimum abort it and
the previous stroke stays. The app then releases the tendon home (not armed: target 0),
and `finish` saves the stroke (and clears `calibrate_at_boot`: a calibration is asked
for, once) and says what to log.

Choosing the numbers: the motor's stall force at `calib_duty` must exceed
`calib_force_n` (80 N motor: 500 permille stalls at 40 N, above the default 30 N), so the
force is reached while still moving slowly (~2 mm/s at 30 N): below the spastic catch
speed, the load cell sees the hand's static resistance, not the catch. `calib_max_mm`
must lie short of the mechanical travel, else the end stop stalls the motor and the
stall fault ends the calibration as an abort.

`Calibration.step` runs once per control period and allocates nothing (integer ticks,
comparisons, references to the floats the caller already holds).
"""
from micropython import const

from core import config
from core.ticks import diff

WAIT = const(0)  # for the tare and a healthy load cell
PULL = const(1)  # retracting
DONE = const(2)  # stroke measured
FAILED = const(3)  # aborted: previous stroke kept

OK = const(0)
FAULT = const(1)
BUTTON = const(2)
TIMEOUT = const(3)
NOT_READY = const(4)
NO_LOAD = const(5)
TOO_SHORT = const(6)
REASONS = ("", "fault", "button pressed", "timed out", "load cell not ready",
           "no resistance at the travel limit", "stroke too short")

MARGIN_MM = 1.0  # stroke = where the force was reached, less this
MIN_STROKE_MM = 5.0  # less than this is not a hand opening: something is wrong
MIN_LOAD_N = 5.0  # at the travel limit, less than this: tendon slack or detached
_WAIT_US = const(5000000)  # load cell ready within this of boot, else give up
_PULL_US = const(10000000)  # the whole retraction


class Calibration:
    def __init__(self, cfg):
        self.duty = cfg["calib_duty"]
        f = cfg["calib_force_n"]
        soft = cfg["force_soft_n"]
        self.force_n = f if f < soft else soft
        self.max_mm = cfg["calib_max_mm"]
        self.state = WAIT
        self.reason = OK
        self.stroke = 0.0
        self.end_mm = 0.0  # where it stopped
        self.end_force = 0.0
        self.elapsed_us = 0
        self._t0 = -1

    def running(self):
        return self.state < DONE

    def step(self, now, x, force, tared, faulted, button, max_duty):
        """One control period. x: tendon position (mm), force: newest tension (N), tared:
        the load cell offset is known, faulted: safety is in the safe state, max_duty:
        safety's limit. Returns the motor duty while it pulls, else 0."""
        if self._t0 < 0:
            self._t0 = now
        if self.state == WAIT:
            if button:
                return self._fail(BUTTON, now, x, force)
            if not tared or faulted:
                if diff(now, self._t0) > _WAIT_US:
                    return self._fail(NOT_READY, now, x, force)
                return 0
            self.state = PULL
            self._t0 = now
        if self.state != PULL:
            return 0
        if faulted:
            return self._fail(FAULT, now, x, force)
        if button:
            return self._fail(BUTTON, now, x, force)
        if force >= self.force_n:
            return self._measured(now, x, force)
        if x >= self.max_mm:
            if force < MIN_LOAD_N:
                return self._fail(NO_LOAD, now, x, force)
            return self._measured(now, x, force)
        if diff(now, self._t0) > _PULL_US:
            return self._fail(TIMEOUT, now, x, force)
        return self.duty if self.duty <= max_duty else max_duty

    def _measured(self, now, x, force):
        s = (x if x < self.max_mm else self.max_mm) - MARGIN_MM
        if s < MIN_STROKE_MM:
            return self._fail(TOO_SHORT, now, x, force)
        self.stroke = int(s * 10.0 + 0.5) / 10.0  # 0.1 mm: what config.json keeps
        self._end(DONE, OK, now, x, force)
        return 0

    def _fail(self, reason, now, x, force):
        self._end(FAILED, reason, now, x, force)
        return 0

    def _end(self, state, reason, now, x, force):
        self.state = state
        self.reason = reason
        self.end_mm = x
        self.end_force = force
        self.elapsed_us = diff(now, self._t0)

    def finish(self, root, cfg, fault_names=()):
        """After step() ended it: on success update cfg and config.json (stroke_mm, and
        calibrate_at_boot cleared). Returns (level, text) for the CALIBRATE log line."""
        where = "%.1f N at %.1f mm after %d ms" % (self.end_force, self.end_mm,
                                                    self.elapsed_us // 1000)
        if self.state != DONE:
            why = REASONS[self.reason]
            if self.reason == FAULT and fault_names:
                why = "fault " + ",".join(fault_names)
            return "W", "aborted: %s (%s); stroke stays %s mm" % (why, where, cfg["stroke_mm"])
        was = cfg["stroke_mm"]
        cfg["stroke_mm"] = self.stroke
        cfg["calibrate_at_boot"] = False
        try:
            config.save(root, {"stroke_mm": self.stroke, "calibrate_at_boot": False})
            saved = "saved"
        except (OSError, ValueError) as e:
            saved = "NOT saved (%r): this boot only" % (e,)
        return "I", "stroke=%.1f mm (%s; was %s mm), %s" % (self.stroke, where, was, saved)
