"""Safety monitor: the veto over every other module (docs/safety.md).

Each control period it is given what the device observed (the load cell's conversions,
the encoder's motion, the motor duty, the EMG frame age, the button) and answers with the
active faults and the largest duty allowed. Safe state (DESIGN.md): stop retracting,
release the tendon so the hand can close, confirm it is slack, motor off (core.release).

- soft force limit: no further retraction while force >= soft (not a fault);
- FORCE_HARD: a conversion at or above the hard limit;
- LOADCELL_SILENT: no conversion for `loadcell_timeout`; LOADCELL_RANGE: a conversion
  out of range or not a number; LOADCELL_STUCK (latched): `loadcell_stuck_reads`
  identical conversions (a working HX711 always has noise in its low bits), identical
  tare samples, or a retraction from home to the end of the stroke that did not raise
  the force by `follow_n` (at the calibrated stroke the hand always pulls back; short of
  it the tendon may lie slack over a wide object in the hand);
- STALL: driven hard, far from target, the encoder still (a jam);
- ENCODER (latched): the encoder moved against the motor's command, stood still while
  a retraction made the tension climb (the tendon moves, the count does not), or counted
  a retraction the motor was not commanded to make (an H-bridge switch failed on: only the
  clutch can stop that);
- EMG_TIMEOUT: no EMG frame for `emg_timeout` while EMG drives the tendon;
- EMG_RATE: over a 1 s window the frames came outside 30..75 Hz, far off the 50 Hz the
  features, the median window and the forest were made for (an armband in another mode,
  a source too fast or too slow; not a lossy link); clears after a window back in range,
  or once EMG no longer drives the tendon;
- ENCODER also when the encoder says home and the tendon is taut (above `slack_n`) for
  `release_confirm_ms` with nothing retracting: the tendon is not where the count says
  (another wait while the force keeps falling `RELAX_N` a wait: still letting go);
- BUTTON_STUCK: a press held longer than `button_max`;
- EXCEPTION: the control step raised.

Every age here is a saturating counter advanced by each period's dt (core.clock), never a
difference of ticks, so nothing expires or revives when the 2**30 us tick wraps. A fault
clears only after its own clearing condition has held for `clear_us` (EMG: frames flowing
for `emg_settle`); latched ones never do. The controller then waits for the user's intent
to allow resuming (core.app).

Units: positions are encoder counts (core.tendon), forces load-cell counts above the tare
(newtons times `loadcell_counts_per_n`): the sensors' own integers, so nothing here makes
a float (a heap object on the device's port) and nothing allocates per call. The limits,
set in mm and N in the configuration, are converted once at construction; they stay floats
and are only ever compared with the integers, which allocates nothing and rounds nothing
(speeds alone are measured in whole counts per second).
"""
from micropython import const

from core import faults
from core.clock import AGE_MAX, age

RELAX_N = 1.0  # N a tendon still letting go sheds per release_confirm wait (ENCODER at home)
RANGE_LIMIT = const(0x7FFFF0)  # HX711 saturates at 0x7FFFFF / -0x800000
_RATE_WINDOW_US = const(1000000)
_COAST_US = const(300000)  # a motor cut at full speed has stopped by then
_N = const(16)  # fault bits


class Safety:
    def __init__(self, cfg, counts_per_mm):
        cpn = cfg["loadcell_counts_per_n"]
        self.counts_per_mm = counts_per_mm
        self.soft = cfg["force_soft_n"] * cpn  # load-cell counts
        self.hard = cfg["force_hard_n"] * cpn
        self.low = cfg["force_min_n"] * cpn  # below: not a tension reading
        self.cool = 0.5 * self.soft  # FORCE_HARD clears below this
        self.follow = cfg["follow_n"] * cpn
        self.climb = 3 * self.follow  # tension climbing this much on a still encoder
        self.loadcell_timeout = cfg["loadcell_timeout_ms"] * 1000
        self.stuck_reads = cfg["loadcell_stuck_reads"]
        self.set_stroke(cfg["stroke_mm"])  # core.app sets it again after a calibration
        self.home = 0.5 * counts_per_mm  # counts: at home, for the follow check
        self.slack = cfg["slack_n"] * cpn  # load-cell counts: below, the tendon is slack
        self.taut_us = cfg["release_confirm_ms"] * 1000
        self.relax = RELAX_N * cpn  # counts a still-releasing tendon sheds per wait
        self.emg_timeout = cfg["emg_timeout_ms"] * 1000
        self.emg_settle = cfg["emg_settle_ms"] * 1000
        self.stall_us = cfg["stall_ms"] * 1000
        self.stall_duty = cfg["stall_duty"]
        self.stall_speed = cfg["stall_speed_mm_s"] * counts_per_mm  # counts per second
        self.stall_error = cfg["stall_error_mm"] * counts_per_mm  # counts
        self.wrong = cfg["encoder_wrong_mm"] * counts_per_mm  # counts
        self.button_max = cfg["button_max_ms"] * 1000
        self.clear_us = cfg["fault_clear_ms"] * 1000
        self.active = 0
        self.force = 0  # load-cell counts above the tare, from the newest usable reading
        self.cell_age = AGE_MAX  # us since the last conversion: none yet
        self._cell_new = False  # a conversion arrived since the last check
        self._held = [0] * _N  # per fault bit: us its clearing condition has held
        self._cell_ok = False  # the last conversion was a usable reading
        self._last_raw = None
        self._same = 0  # identical conversions in a row
        self._stall = 0  # us driven without encoder motion
        self._stall_f = 0  # force when that began
        self._drive = 0  # sign of the drive being watched for encoder motion
        self._drive_dx = 0  # encoder motion during it, counts
        self._idle = 0  # us without a retracting command ...
        self._idle_dx = 0  # ... and the retraction counted meanwhile, once it coasted out
        self._taut = 0  # us the tendon has been taut at "home" with nothing retracting
        self._taut_f = 0  # the force when the first of those waits began
        self._waits = 0  # waits that ended with the force still falling, in a row
        self._follow_f = None  # force at the start of a retraction from home
        self._emg_flow = 0  # us frames have been flowing
        self._pressed = 0  # us the button has been held
        self._exc = False
        self._rate_t = 0  # us into the frame-rate window
        self._rate_n = 0  # frames in it
        self._rate_ok = True

    def set_stroke(self, stroke_mm):
        self.stroke = stroke_mm
        self.full = (stroke_mm - 0.5) * self.counts_per_mm  # counts: at the stroke's end

    # observations -------------------------------------------------------------

    # heap-locked in tests/mp/alloc_cases.py
    def loadcell_sample(self, raw, offset):
        """A conversion arrived (raw HX711 counts; offset: the tare). Returns True when it
        was a usable force reading."""
        self.cell_age = 0
        self._cell_new = True
        self._cell_ok = False
        if not isinstance(raw, int) or raw >= RANGE_LIMIT or raw <= -RANGE_LIMIT:
            self._raise(faults.LOADCELL_RANGE)
            return False
        if raw == self._last_raw:
            self._same += 1
            if self._same >= self.stuck_reads - 1:
                self._raise(faults.LOADCELL_STUCK)
        else:
            self._same = 0
        self._last_raw = raw
        f = raw - offset
        if f < self.low:
            self._raise(faults.LOADCELL_RANGE)
            return False
        self._cell_ok = True
        self.force = f
        if f >= self.hard:
            self._raise(faults.FORCE_HARD)
        return True

    def tare_suspect(self):
        """The tare's conversions were all identical: the ADC is stuck since boot."""
        self._raise(faults.LOADCELL_STUCK)

    def frames(self, n):
        """n EMG frames were made this period."""
        self._rate_n += n

    # heap-locked in tests/mp/alloc_cases.py
    def check(self, dt, duty, dx, error, x, emg_age, emg_needed, button):
        """Once per control period, after the sensors were read. dt: us since the last
        check; duty: the command in force over it; dx and x (counts): the encoder's motion
        over it and position; error: target - x; emg_age: us since the last EMG frame
        (None: the link is down)."""
        # a conversion read this period is new now, however late the period came: a period
        # the loop was late for (a flash erase, a collection) is the watchdog's to judge
        if self._cell_new:
            self._cell_new = False
        else:
            self.cell_age = age(self.cell_age, dt)
        if self.cell_age > self.loadcell_timeout:
            self._raise(faults.LOADCELL_SILENT)
        self._encoder(dt, duty, dx, error, x)
        if emg_needed and (emg_age is None or emg_age > self.emg_timeout):
            self._emg_flow = 0
            self._raise(faults.EMG_TIMEOUT)
        else:
            self._emg_flow = age(self._emg_flow, dt)
        self._rate(dt, emg_needed and emg_age is not None and emg_age <= self.emg_timeout)
        if button:
            self._pressed = age(self._pressed, dt)
            if self._pressed > self.button_max:
                self._raise(faults.BUTTON_STUCK)
        else:
            self._pressed = 0
        self._clear(dt, duty, button)
        return self.active

    def exception(self):
        self._raise(faults.EXCEPTION)

    def latch(self, code):
        self._raise(code)

    # heap-locked in tests/mp/alloc_cases.py
    def max_duty(self):
        """Largest duty allowed now: nothing that retracts in the safe state, at the soft
        force limit, or while the force cannot be measured."""
        if self.active & faults.SAFE_MASK or self.force >= self.soft or not self._cell_ok:
            return 0
        return 1000

    def safe(self):
        return bool(self.active & faults.SAFE_MASK)

    def pressed_us(self):
        return self._pressed

    def force_trusted(self):
        return self._cell_ok and not self.active & faults.LOADCELL_BAD

    # checks ----------------------------------------------------------------------

    # heap-locked in tests/mp/alloc_cases.py
    def _encoder(self, dt, duty, dx, error, x):
        driven = duty >= self.stall_duty or duty <= -self.stall_duty
        sign = 0 if not driven else (1 if duty > 0 else -1)
        if sign != self._drive:  # a new drive: watch its motion from here
            self._drive = sign
            self._drive_dx = 0
        elif sign:
            self._drive_dx += dx
            if -sign * self._drive_dx > self.wrong:
                self._raise(faults.ENCODER)  # moving against the command: wired reversed
        # nothing commanded for a while (a retraction coasts out first): still retracting
        # means a switch of the H-bridge is stuck on
        if duty > 0:
            self._idle = 0
            self._idle_dx = 0
        else:
            self._idle = age(self._idle, dt)
            if self._idle >= _COAST_US:
                self._idle_dx += dx
                if self._idle_dx > self.wrong:
                    self._raise(faults.ENCODER)
        # home by the count, nothing retracting, and yet the tendon pulls: the count lies.
        # Unless it is still letting go: a release's last millimetre, slowed by late
        # periods, can hold it above slack past the wait, the force falling all along
        # (the soak's false ENCODER). Another wait only while the force keeps pace, `relax`
        # below the first wait's force per wait: at most (first - slack) / relax waits,
        # and a force that swings (clonus) or holds gets no more than its fall allows
        if x <= self.home and duty <= 0 and self.force_trusted() and self.force > self.slack:
            if self._taut == 0 and self._waits == 0:
                self._taut_f = self.force
            self._taut = age(self._taut, dt)
            if self._taut >= self.taut_us:
                self._waits += 1
                if self._taut_f - self.force >= self.relax * self._waits:
                    self._taut = 0
                else:
                    self._raise(faults.ENCODER)
        else:
            self._taut = 0
            self._waits = 0
        # speed |dx| / dt in counts per second, whole counts
        still = dt > 0 and abs(dx) * 1000000 // dt < self.stall_speed
        if driven and still and abs(error) > self.stall_error:
            if self._stall == 0:
                self._stall_f = self.force
            self._stall = age(self._stall, dt)
            if self._stall >= self.stall_us:
                # retracting and the tension climbing: the tendon moves, the count does not
                # (a jammed spool holds its tension or relaxes as the hand settles)
                if duty > 0 and self.force_trusted() \
                        and self.force - self._stall_f > self.climb:
                    self._raise(faults.ENCODER)
                else:
                    self._raise(faults.STALL)
        else:
            self._stall = 0
        if not self.force_trusted():
            self._follow_f = None
        elif x < self.home and duty <= 0:
            self._follow_f = self.force  # at home: the next retraction starts from here
        elif self._follow_f is not None and x > self.full and duty > 0:
            if self.force - self._follow_f < self.follow:
                self._raise(faults.LOADCELL_STUCK)
            self._follow_f = None

    # heap-locked in tests/mp/alloc_cases.py
    def _rate(self, dt, watching):
        if not watching:  # EMG not driving (or a gap, which EMG_TIMEOUT owns): no verdict
            self._rate_t = self._rate_n = 0
            self._rate_ok = True
            return
        self._rate_t += dt
        if self._rate_t < _RATE_WINDOW_US:
            return
        # frames per window vs 50 Hz: n * 1e6 / t within 30..75 Hz, in integers. What it is
        # for is another rate (an armband in another mode: 2x, 0.5x); a lossy link (a tenth
        # of the notifications lost) or the burst after a stall stays inside
        n, t = self._rate_n, self._rate_t
        self._rate_ok = 30 * t <= n * 1000000 <= 75 * t
        if not self._rate_ok:
            self._raise(faults.EMG_RATE)
        self._rate_t = self._rate_n = 0

    # heap-locked in tests/mp/alloc_cases.py
    def _clear(self, dt, duty, button):
        """Advance every clearing condition by dt; clear what held long enough."""
        a = self.active
        if not a:
            return
        ok = 0
        if self.cell_age <= self.loadcell_timeout:
            ok |= faults.LOADCELL_SILENT
        if self._cell_ok:
            ok |= faults.LOADCELL_RANGE
            if self.force < self.cool:
                ok |= faults.FORCE_HARD
        if duty == 0:  # the release finished or nothing is driven
            ok |= faults.STALL
        if not button:
            ok |= faults.BUTTON_STUCK
        if not self._exc:
            ok |= faults.EXCEPTION
        if self._rate_ok:
            ok |= faults.EMG_RATE
        self._exc = False
        held = self._held
        for i in range(_N):
            bit = 1 << i
            if not a & bit or bit & faults.LATCHED:
                continue
            if bit == faults.EMG_TIMEOUT:
                if self._emg_flow >= self.emg_settle:  # the settling time is its hold
                    a &= ~bit
                continue
            if ok & bit:
                held[i] = age(held[i], dt)
                if held[i] >= self.clear_us:
                    a &= ~bit
            else:
                held[i] = 0
        self.active = a

    def _raise(self, code):
        self.active |= code
        if code == faults.EXCEPTION:
            self._exc = True
        i = 0
        while code > 1:
            code >>= 1
            i += 1
        self._held[i] = 0
