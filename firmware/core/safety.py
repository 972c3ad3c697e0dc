"""Safety monitor: the veto over every other module.

Each control period it is given what the device observes (tendon force, load cell
health, motor duty and motion, EMG frame age) and answers with the active faults and the
largest duty allowed. Safe state (DESIGN.md): stop retracting, release the tendon so the
hand can close, then motor off. Never hold the hand open against the user.

- soft force limit: no further retraction while force >= soft (not a fault);
- hard force limit: FORCE_HARD, release at once;
- load cell silent for longer than `loadcell_timeout` or reading out of range or not a
  number: LOADCELL_SILENT / LOADCELL_RANGE (without force sensing nothing may pull);
- motor stalled: driven hard, far from its target, without moving: STALL;
- no EMG frame for longer than `emg_timeout` while EMG drives the tendon: EMG_TIMEOUT.

A fault clears only after its own clearing condition has held for `clear_us` (for EMG,
frames flowing for `emg_settle`); the
controller then waits for the user's intent to allow resuming (core.app).
"""
from micropython import const

from core import faults
from core.ticks import diff

RANGE_LIMIT = const(0x7FFFF0)  # HX711 saturates at 0x7FFFFF / -0x800000


class Safety:
    def __init__(self, cfg):
        self.soft_n = cfg["force_soft_n"]
        self.hard_n = cfg["force_hard_n"]
        self.min_n = cfg["force_min_n"]
        self.loadcell_timeout = cfg["loadcell_timeout_ms"] * 1000
        self.emg_timeout = cfg["emg_timeout_ms"] * 1000
        self.emg_settle = cfg["emg_settle_ms"] * 1000
        self.stall_us = cfg["stall_ms"] * 1000
        self.stall_duty = cfg["stall_duty"]
        self.stall_speed = cfg["stall_speed_mm_s"]
        self.stall_error = cfg["stall_error_mm"]
        self.clear_us = cfg["fault_clear_ms"] * 1000
        self.active = 0
        self.force = 0.0
        self._since = {}  # fault -> tick its clearing condition started to hold
        self._last_cell = None
        self._stall_start = None
        self._emg_flow_start = None

    # observations -------------------------------------------------------------

    def loadcell_sample(self, raw, now, offset, counts_per_n):
        """A conversion arrived. Returns True when it was a usable force reading."""
        self._last_cell = now
        if not isinstance(raw, int) or raw >= RANGE_LIMIT or raw <= -RANGE_LIMIT:
            self._raise(faults.LOADCELL_RANGE, now)
            return False
        f = (raw - offset) / counts_per_n
        if f < self.min_n:
            self._raise(faults.LOADCELL_RANGE, now)
            return False
        self._ok(faults.LOADCELL_RANGE, now)
        self.force = f
        if f >= self.hard_n:
            self._raise(faults.FORCE_HARD, now)
        elif f < self.soft_n * 0.5:
            self._ok(faults.FORCE_HARD, now)
        return True

    def check(self, now, duty, speed, error, emg_age, emg_needed):
        """Once per control period, after the sensors were read."""
        if self._last_cell is None or diff(now, self._last_cell) > self.loadcell_timeout:
            self._raise(faults.LOADCELL_SILENT, now)
        else:
            self._ok(faults.LOADCELL_SILENT, now)
        stalled = (
            (duty >= self.stall_duty or duty <= -self.stall_duty)
            and abs(speed) < self.stall_speed
            and abs(error) > self.stall_error
        )
        if stalled:
            if self._stall_start is None:
                self._stall_start = now
            elif diff(now, self._stall_start) >= self.stall_us:
                self._raise(faults.STALL, now)
        else:
            self._stall_start = None
            if duty == 0:  # the release finished or nothing is driven: clearable
                self._ok(faults.STALL, now)
        if emg_needed and (emg_age is None or emg_age > self.emg_timeout):
            self._emg_flow_start = None
            self._raise(faults.EMG_TIMEOUT, now)
        else:
            if self._emg_flow_start is None:
                self._emg_flow_start = now
            if not emg_needed or diff(now, self._emg_flow_start) >= self.emg_settle:
                self.active &= ~faults.EMG_TIMEOUT  # the settling time is its clear hold
        self._ok(faults.EXCEPTION, now)
        return self.active

    def exception(self, now):
        self._raise(faults.EXCEPTION, now)

    def max_duty(self):
        """Largest duty allowed now: nothing that retracts in the safe state or at the
        soft force limit."""
        if self.active & faults.SAFE_MASK or self.force >= self.soft_n:
            return 0
        return 1000

    def safe(self):
        return bool(self.active & faults.SAFE_MASK)

    # fault bookkeeping ------------------------------------------------------------

    def _raise(self, code, now):
        self.active |= code
        self._since[code] = None

    def _ok(self, code, now):
        if not self.active & code:
            return
        t0 = self._since.get(code)
        if t0 is None:
            self._since[code] = now
        elif diff(now, t0) >= self.clear_us:
            self.active &= ~code
