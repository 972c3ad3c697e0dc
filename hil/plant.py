"""The physical world of the orthosis: motor, tendon, spastic hand, load cell, encoder.

Pure CPython scalar model, advanced in lockstep with the emulator's virtual clock by
`Plant.advance(t_us)`. Internal substeps lie on an absolute grid of
`PlantParams.substep_us` (1 ms by default) and are also cut at every HX711 conversion
instant and at the end of a force spike, so the result does not depend on how the
harness slices time as long as it calls on grid points. Everything random comes from
one `random.Random(seed)`; equal seeds and equal inputs give bit-identical runs.

Sign conventions (as docs/board-interface.md): duty is signed permille, positive
retracts the tendon (opens the hand). Tendon position x [mm] is 0 when fully extended
(the hand is free to close) and grows with retraction. Hand opening y [mm] is expressed
in tendon millimetres, 0 = the closed resting posture (fist-ish).

1. Motor and gearbox (Pololu 210:1 micro metal gearmotor class, H-bridge)
-------------------------------------------------------------------------
Normalised command u = duty / 1000 in [-1, 1]. Linear speed-torque line referred to the
tendon:

    F_m(u, v) = F_stall * (u - v / v_max)          [N]    F_stall = 80 N, v_max = 15 mm/s

The reflected rotor inertia gives a first-order velocity lag of time constant tau_m:

    M dv/dt = F_m(u, v) - L(v)          M = tau_m * F_stall / v_max   [N s^2/mm]

(tau_m = 25 ms, M = 0.133 N s^2/mm). Forward efficiency is folded into the ratings; so
while the motor drives the load (v > 0) the load is the full tension, L = F_t. When the
tendon drives the spool backwards (v < 0) the high-ratio spur train loses most of the
load to friction: only the part above the backdrive threshold F_bd reaches the rotor,
scaled by a backdrive efficiency eta_b,

    L(v < 0) = eta_b * max(0, F_t - F_bd)          F_bd = 40 N, eta_b = 0.5

and at rest the gearbox sticks (Karnopp stiction: a spool slowing down through
|v| < 0.02 mm/s stops) unless F_stall*u > F_t (the motor wins, retracts) or
F_stall*u < eta_b*max(0, F_t - F_bd) (extends, driven by the motor and/or back-driven
by the hand). Consequences: with u = 0 the spool holds any tension
up to 40 N without creep; above it, it back-drives slowly against the rotor's braking
line (u = 0 keeps the F_stall*(-v/v_max) term: the reflected no-load drag of a 210:1
train stops the spool within a few tau_m anyway), e.g. ~0.8 mm/s at 48 N and ~3.8 mm/s
at 80 N. Extending with u = -1 under tension runs at about -v_max. Friction only exists
under load, so a slack tendon extends freely. Velocity is updated implicitly in the
back-EMF term (stable for any substep). Hard end stops: 0 <= x <= travel_mm (25 mm);
hitting one zeroes the velocity, the motor's force goes into the stop, not the tendon.
Fault `motor_stall()`: the spool jams, v = 0, x frozen, whatever the duty.

Duty 0 coasts (the H-bridge's inputs both low: no current, no back-EMF braking): the
electrical term F_stall*(u - v/v_max) is replaced by the train's own drag c_drag*v
(no-load friction, ~4 % of the stall force at full speed), so a spool driven at speed
runs on briefly until the load or the friction stops it.

Clutch (core/mechanics.py; power-to-engage, open without power): between gearbox and
spool. Engaged, motor and spool move together (the model above). Open, the motor spins
unloaded on its own (the encoder, on the motor shaft, follows the motor, not the
tendon) and the spool is free but for a Coulomb drag F_sd and a viscosity b_sd: the
hand's flexion pulls the tendon out at v = -(F_t - F_sd) / b_sd while F_t > F_sd, so the
hand closes on its own tone within a few hundred ms. Re-engaging locks the two again at
their new relative position (the firmware must home before it trusts the count).

2. Tendon
---------
A series spring that only pulls, with a small pretension spring keeping it in its
sheath:

    F_t = F_pre + k_s * max(0, x - y)             k_s = 10 N/mm, F_pre = 0.5 N

x > y: taut, the tendon drags the hand open; x <= y: slack, F_t = F_pre ~ 0.

3. Hand (quasi-static, massless, spastic flexion tone)
------------------------------------------------------
Static flexion force resisting opening, with the subject's voluntary effort
e_open, e_close in [0, 1] and an external spike (a spasm / catch on the tendon):

    F_s(y) = F_tone + k_h * y - e_open * F_effort + e_close * F_close + F_spike
    F_tone = F_tone0 + F_tone_mas * MAS           (2 N + 3 N per MAS unit)
    k_h = 2.5 N/mm, F_effort = 15 N (weak extensors), F_close = 30 N

Velocity-dependent resistance: passive viscosity b_h plus a spastic catch above the
stretch speed v_c, scaled by the Modified-Ashworth-like `spasticity` MAS in 0..4:

    F_d(ydot) = b_h * ydot + b_s * MAS * max(0, ydot - v_c)
    b_h = 0.3 N s/mm, b_s = 1.5 N s/mm per MAS, v_c = 4 mm/s

The hand has no mass: F_t = F_s(y) + F_d(ydot), solved for ydot (F_d is monotonic and
piecewise linear) and integrated implicitly in y, within the constraints
y_min <= y <= hand_max_mm (30 mm, anatomical full extension), y_min = 0 or the width
of a grasped object. Free equilibrium (slack tendon, F_t = F_pre):
y_free = max(0, (F_pre - F_s(0)) / k_h); without effort the hand rests closed at y = 0
with F_tone pressing it there. The implicit step keeps the tension continuous when a
slack hand snaps shut onto the tendon (the force builds over b_h / (k_s + k_h) = 24 ms).

Typical numbers at MAS 2 (F_tone = 8 N): held quasi-statically at tendon position x
the tension is F_t = (F_tone + k_h x) / (1 + k_h / k_s), 46 N at x = 20 mm and 56 N at
25 mm; opening from rest at full duty adds the catch while the speed is high and the
motor slows under load (v = v_max (1 - F_t / F_stall)), peaking at ~50 N for a 20 mm
stroke and ~57 N for 25 mm (43..62 N over MAS 0..4). Spikes, closing effort and
holding at the stroke end push it towards the 50-80 N band reported for pick-and-place
with an 80 N stall motor. Against a rigidly held hand the motor stalls at exactly
F_stall * u; once stopped, the gearbox only slips back above F_bd + F_stall*u/eta_b
(40 N idle, 200 N at full duty), so spikes can exceed the stall force.

Object: `grasp_object(w)` puts an object of width w mm in the hand (only possible if the
hand is open wider than w); the hand then cannot close below w. `holding` is True when
y is at w and the flexion force pressing on the object, F_s(w) - F_t, is at least
grip_threshold_n (3 N).

4. Load cell + HX711
--------------------
A 20 kg (196.1 N) bar cell, 2 mV/V rated output, excited ratiometrically from the
HX711's AVDD = 3.3 V: 6.6 mV at full scale, 33.65 uV/N. HX711 channel A, gain 128:
full-scale differential input +-0.5*AVDD/128 = +-12.89 mV over +-2^23 counts, i.e.
1.537 nV per count:

    counts_per_n = 33.65e-6 / 1.537e-9 = 21 898 counts/N   (saturates near 376 N)

    raw = clamp(round(offset + counts_per_n * F_t + N(0, sigma)), -0x800000, 0x7FFFFF)

offset 150 000 counts (~6.9 N: zero-load bridge imbalance, the firmware tares it);
sigma = 100 counts rms (datasheet 90 nV rms at 80 SPS = 59 counts, plus board noise),
~5 mN. RATE pin high: a conversion every 12.5 ms (80 SPS) at a seed-dependent phase;
each conversion samples F_t at its instant; an unread result is overwritten by the next
(like DOUT). Faults: "silent" (DOUT stuck high, no conversions ever), "saturated" (every
conversion reads 0x7FFFFF), "frozen" (conversions keep coming with the value of the
moment the fault began: a chip or driver that stopped converting), "low" (DOUT stuck
low: every read shifts out zeros, raw 0).

5. Encoder and button
---------------------
Quadrature count = round(x_motor * counts_per_mm) + (counts lost while stuck), where
x_motor is the motor's position in tendon mm (= x while the clutch is engaged). The
counts per mm, the no-load speed and the stall force all come from core/mechanics.py,
the drive train the firmware's boards use too: 12 CPR motor encoder x 210 = 2520 counts
per spool turn on a 4 mm spool (12.57 mm per turn): 200.5 counts/mm, ~15 mm/s at ~72 rpm,
80 N at 16 N cm. Faults: `encoder_stuck()` freezes the count (broken cable; motion
meanwhile is lost); `encoder_reversed()` counts the other way (channels swapped).
`button` is a plain attribute the harness sets.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from host.firmware import use_firmware

use_firmware()
from core import mechanics  # noqa: E402

HX711_MAX = 0x7FFFFF
HX711_MIN = -0x800000

# 20 kg cell, 2 mV/V, 3.3 V excitation, HX711 gain 128 (see module docstring, section 4)
_LOADCELL_FS_N = 20.0 * 9.80665
_LOADCELL_V_PER_N = 2e-3 * 3.3 / _LOADCELL_FS_N
_HX711_V_PER_COUNT = 0.5 * 3.3 / 128.0 / 2**23
COUNTS_PER_N_DEFAULT = _LOADCELL_V_PER_N / _HX711_V_PER_COUNT  # ~21 898

LOADCELL_FAULTS = (None, "silent", "saturated", "frozen", "low")

# Karnopp stick band [mm/s]: a spool slowing down below this stops and sticks
_V_STICK = 0.02


@dataclass
class PlantParams:
    # mechanics
    travel_mm: float = mechanics.TRAVEL_MM  # tendon end stops at 0 and travel_mm
    initial_x_mm: float = 0.0
    # motor + gearbox
    v_max_mm_s: float = mechanics.NO_LOAD_MM_S  # no-load tendon speed at full duty
    f_stall_n: float = mechanics.STALL_FORCE_N  # stall force at full duty
    motor_tau_s: float = 0.025  # first-order velocity lag (reflected rotor inertia)
    backdrive_threshold_n: float = 40.0  # tension the idle gearbox holds without creep
    backdrive_efficiency: float = 0.5  # share of the tension above threshold that back-drives
    coast_drag: float = 0.04  # coasting: friction at v_max, as a share of the stall force
    # clutch (open: the spool is free but for this drag)
    spool_drag_n: float = 1.0
    spool_damping_ns_per_mm: float = 0.3
    # tendon
    tendon_k_n_per_mm: float = 10.0  # series compliance (load cell, cable, sheath)
    pretension_n: float = 0.5
    # hand
    spasticity: float = 2.0  # Modified-Ashworth-like, 0..4
    hand_k_n_per_mm: float = 2.5
    tone_base_n: float = 2.0  # flexion tone at MAS 0
    tone_per_mas_n: float = 3.0
    hand_damping_ns_per_mm: float = 0.3  # passive viscosity
    catch_speed_mm_s: float = 4.0  # stretch speed above which the spastic catch acts
    spastic_gain_ns_per_mm: float = 1.5  # extra viscosity above the catch, per MAS unit
    max_effort_n: float = 15.0  # voluntary extension at open effort 1
    max_close_effort_n: float = 30.0  # voluntary flexion at close effort 1
    hand_max_mm: float = 30.0  # anatomical full extension, in tendon mm
    grip_threshold_n: float = 3.0  # flexion force on an object that counts as holding it
    # load cell + HX711
    offset_counts: int = 150_000
    counts_per_n: float = COUNTS_PER_N_DEFAULT
    noise_counts: float = 100.0  # gaussian, rms
    hx_period_us: int = 12_500  # 80 samples/s
    # encoder
    counts_per_mm: float = mechanics.COUNTS_PER_MM
    # integration
    substep_us: int = 1000

    def __post_init__(self) -> None:
        checks = (
            (self.travel_mm > 0, "travel_mm must be > 0"),
            (0 <= self.initial_x_mm <= self.travel_mm, "initial_x_mm outside the stops"),
            (self.v_max_mm_s > 0 and self.f_stall_n > 0, "motor ratings must be > 0"),
            (self.motor_tau_s >= 0, "motor_tau_s must be >= 0"),
            (self.backdrive_threshold_n >= 0, "backdrive_threshold_n must be >= 0"),
            (0 <= self.backdrive_efficiency <= 1, "backdrive_efficiency must be in 0..1"),
            (0 < self.coast_drag <= 1, "coast_drag must be in (0, 1]"),
            (self.spool_drag_n >= 0 and self.spool_damping_ns_per_mm > 0,
             "spool drag must be >= 0 and its damping > 0"),
            (self.tendon_k_n_per_mm > 0, "tendon_k_n_per_mm must be > 0"),
            (self.pretension_n >= 0, "pretension_n must be >= 0"),
            (0 <= self.spasticity <= 4, "spasticity must be in 0..4"),
            (self.hand_k_n_per_mm >= 0, "hand_k_n_per_mm must be >= 0"),
            (self.hand_damping_ns_per_mm > 0, "hand_damping_ns_per_mm must be > 0"),
            (self.spastic_gain_ns_per_mm >= 0, "spastic_gain_ns_per_mm must be >= 0"),
            (self.catch_speed_mm_s >= 0, "catch_speed_mm_s must be >= 0"),
            (self.max_effort_n >= 0 and self.max_close_effort_n >= 0, "efforts must be >= 0"),
            (self.hand_max_mm > 0, "hand_max_mm must be > 0"),
            (self.counts_per_mm > 0, "counts_per_mm must be > 0"),
            (self.noise_counts >= 0, "noise_counts must be >= 0"),
            (self.hx_period_us > 0, "hx_period_us must be > 0"),
            (0 < self.substep_us <= 1000, "substep_us must be in 1..1000"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def tone_n(self) -> float:
        return self.tone_base_n + self.tone_per_mas_n * self.spasticity


def _clamp01(v: float) -> float:
    if not v > 0.0:  # also NaN
        return 0.0
    return 1.0 if v > 1.0 else float(v)


class Plant:
    """Motor, tendon, hand, load cell, encoder and button, on a virtual clock in us."""

    def __init__(self, params: PlantParams | None = None, seed: int = 0) -> None:
        p = params if params is not None else PlantParams()
        self.params = p
        self._rng = random.Random(seed)
        self._t = 0
        self._u = 0.0
        self._x = float(p.initial_x_mm)
        self._v = 0.0
        self._y = 0.0
        self._open = 0.0
        self._close = 0.0
        self._flex0 = 0.0  # F_s(0) without spike: tone + efforts
        self._update_flex0()
        self._y = self.hand_free_mm
        self._object: float | None = None
        self._spike_n = 0.0
        self._spike_end = -1
        self._jammed = False
        self._bridge: float | None = None
        self._engaged = True
        self._mx = self._x  # the motor's position in tendon mm (the encoder's shaft)
        self._vm = 0.0  # the motor's speed while the clutch is open
        self._enc_stuck: int | None = None
        self._enc_offset = 0
        self._enc_sign = 1
        self._lc_fault: str | None = None
        self._lc_frozen = 0
        self._next_conv = 1 + self._rng.randrange(p.hx_period_us)
        self._conv_value = 0
        self._conv_new = False
        self._conversions = 0
        self.button = False
        self._ft = self._tension(self._x, self._y)
        self._peak = self._ft

    # ----------------------------------------------------------------- inputs

    def set_duty(self, permille: int, powered: bool = True) -> None:
        """Signed motor duty, -1000..1000 (clamped); positive retracts the tendon.
        Unpowered, the bridge drives nothing, stuck switch or not."""
        d = int(permille)
        d = 1000 if d > 1000 else (-1000 if d < -1000 else d)
        if not powered:
            self._u = 0.0
        else:
            self._u = d / 1000.0 if self._bridge is None else self._bridge

    def bridge_stuck(self, permille: int | None) -> None:
        """Fault: an H-bridge switch fails on and the motor sees this duty whatever it is
        commanded (None: repaired). Power off still stops it (the rig's cuts and resets)."""
        self._bridge = None if permille is None else max(-1.0, min(1.0, permille / 1000.0))
        if self._bridge is not None:
            self._u = self._bridge

    @property
    def duty(self) -> int:
        return round(self._u * 1000.0)

    def set_clutch(self, engaged: bool) -> None:
        """Engage (motor holds the spool) or open (spool free) the clutch."""
        engaged = bool(engaged)
        if engaged and not self._engaged:
            self._v = 0.0  # the two sides lock at their current positions
            self._vm = 0.0
        elif not engaged and self._engaged:
            self._vm = self._v
        self._engaged = engaged

    @property
    def clutch_engaged(self) -> bool:
        return self._engaged

    def set_effort(self, open_effort: float, close_effort: float = 0.0) -> None:
        """The subject's voluntary extension / flexion effort, each 0..1 (clamped)."""
        self._open = _clamp01(open_effort)
        self._close = _clamp01(close_effort)
        self._update_flex0()

    def force_spike(self, newtons: float, duration_us: int) -> None:
        """An extra flexion pull at the hand end of the tendon (spasm, the hand catching)
        from now for duration_us. Reaches the load cell whenever the tendon is taut;
        with a slack tendon it only closes the hand faster. Replaces a running spike."""
        if duration_us < 0:
            raise ValueError("duration_us must be >= 0")
        self._spike_n = float(newtons)
        self._spike_end = self._t + int(duration_us)

    def grasp_object(self, width_mm: float) -> bool:
        """Put an object of width_mm in the hand. Only possible when the hand is open
        wider than the object; returns False (nothing changes) otherwise."""
        if width_mm < 0:
            raise ValueError("width_mm must be >= 0")
        if self._y < width_mm:
            return False
        self._object = float(width_mm)
        return True

    def release_object(self) -> None:
        self._object = None

    # ----------------------------------------------------------------- faults

    def loadcell_fault(self, kind: str | None) -> None:
        """None (healthy), "silent" (DOUT stuck high) or "saturated" (reads 0x7FFFFF)."""
        if kind not in LOADCELL_FAULTS:
            raise ValueError(f"unknown load cell fault {kind!r}")
        if kind == "frozen" and self._lc_fault != "frozen":
            self._lc_frozen = self._conv_value
        self._lc_fault = kind
        if kind == "silent":
            self._conv_new = False

    def encoder_stuck(self, stuck: bool = True) -> None:
        """Freeze the encoder count (broken cable); on repair counting resumes from the
        frozen value, the motion in between is lost."""
        if stuck and self._enc_stuck is None:
            self._enc_stuck = self.encoder_counts()
        elif not stuck and self._enc_stuck is not None:
            self._enc_offset = self._enc_stuck - self._raw_counts()
            self._enc_stuck = None

    def encoder_reversed(self, reversed_: bool = True) -> None:
        """Count the other way from now on (channels A and B swapped)."""
        sign = -1 if reversed_ else 1
        if sign != self._enc_sign and self._enc_stuck is None:
            now = self.encoder_counts()
            self._enc_sign = sign
            self._enc_offset += now - self.encoder_counts()
        self._enc_sign = sign

    def motor_stall(self, jammed: bool = True) -> None:
        """Jam the spool: it stops at once and stays put whatever the duty."""
        self._jammed = bool(jammed)
        if jammed:
            self._v = 0.0

    # ----------------------------------------------------------------- outputs

    @property
    def t_us(self) -> int:
        return self._t

    @property
    def x_mm(self) -> float:
        return self._x

    @property
    def v_mm_s(self) -> float:
        return self._v

    @property
    def hand_mm(self) -> float:
        return self._y

    @property
    def hand_free_mm(self) -> float:
        """Where the hand would rest on its own (no tendon, no object, no spike)."""
        k = self.params.hand_k_n_per_mm
        pull = self.params.pretension_n - self._flex0
        if pull <= 0.0:
            return 0.0
        if k <= 0.0:
            return self.params.hand_max_mm
        return min(self.params.hand_max_mm, pull / k)

    @property
    def tension_n(self) -> float:
        return self._ft

    @property
    def peak_tension_n(self) -> float:
        return self._peak

    def reset_peak(self) -> None:
        self._peak = self._ft

    @property
    def object_mm(self) -> float | None:
        return self._object

    @property
    def grip_n(self) -> float:
        """Flexion force the hand presses onto the grasped object (0 without contact)."""
        w = self._object
        if w is None or self._y > w + 1e-6:
            return 0.0
        spike = self._spike_n if self._t < self._spike_end else 0.0
        fs = self._flex0 + spike + self.params.hand_k_n_per_mm * self._y
        return max(0.0, fs - self._ft)

    @property
    def holding(self) -> bool:
        return self._object is not None and self.grip_n >= self.params.grip_threshold_n

    def encoder_counts(self) -> int:
        if self._enc_stuck is not None:
            return self._enc_stuck
        return self._raw_counts() + self._enc_offset

    @property
    def loadcell_silent(self) -> bool:
        """DOUT stuck high (the HX711 'silent' fault)."""
        return self._lc_fault == "silent"

    @property
    def next_conversion_us(self) -> int | None:
        """Virtual time of the next HX711 conversion; None while silent."""
        return None if self._lc_fault == "silent" else self._next_conv

    @property
    def conversion_pending(self) -> bool:
        """A conversion completed and was not polled yet (DOUT low)."""
        return self._conv_new

    @property
    def conversions(self) -> int:
        """Conversions completed so far (including unread and silent ones)."""
        return self._conversions

    def poll_conversion(self) -> int | None:
        """The latest conversion if one completed since the last poll, else None.
        Unread conversions are overwritten (only the newest is kept). None forever
        while the chip is silent."""
        if not self._conv_new:
            return None
        self._conv_new = False
        if self._lc_fault == "saturated":
            return HX711_MAX
        if self._lc_fault == "frozen":
            return self._lc_frozen
        if self._lc_fault == "low":
            return 0
        return self._conv_value

    # ----------------------------------------------------------------- dynamics

    def advance(self, t_us: int) -> None:
        """Integrate from t_us (current) to t_us (target, monotonic)."""
        t_end = int(t_us)
        t = self._t
        if t_end < t:
            raise ValueError(f"time goes forward only: {t_end} < {t}")
        if t_end == t:
            return
        p = self.params
        # constants as locals: this loop runs ~1000 times per simulated second
        fs = p.f_stall_n
        c_emf = fs / p.v_max_mm_s  # N per mm/s
        m = p.motor_tau_s * c_emf
        fbd = p.backdrive_threshold_n
        eta = p.backdrive_efficiency
        ks = p.tendon_k_n_per_mm
        pre = p.pretension_n
        kh = p.hand_k_n_per_mm
        bh = p.hand_damping_ns_per_mm
        bs = p.spastic_gain_ns_per_mm * p.spasticity
        vc = p.catch_speed_mm_s
        bh_vc = bh * vc
        bsum = bh + bs
        bs_vc = bs * vc
        travel = p.travel_mm
        ymax = p.hand_max_mm
        ymin = self._object if self._object is not None else 0.0
        step_us = p.substep_us
        period = p.hx_period_us
        fsu = fs * self._u
        # coasting (duty 0): no electrical term, only the train's own drag
        c_v = c_emf if self._u != 0.0 else p.coast_drag * fs / p.v_max_mm_s
        flex0 = self._flex0
        jammed = self._jammed
        engaged = self._engaged
        sd = p.spool_drag_n
        bsd = p.spool_damping_ns_per_mm
        v_stick = _V_STICK
        x = self._x
        v = self._v
        mx = self._mx
        vm = self._vm
        y = self._y
        ft = self._ft
        peak = self._peak
        nc = self._next_conv
        spike_end = self._spike_end
        spike_n = self._spike_n

        while t < t_end:
            tn = t - t % step_us + step_us  # on the absolute grid: slicing-independent
            if tn > t_end:
                tn = t_end
            if nc < tn:
                tn = nc
            if t < spike_end < tn:
                tn = spike_end
            dt = (tn - t) * 1e-6
            flex = flex0 + spike_n if t < spike_end else flex0
            still = engaged and v == 0.0  # perhaps at rest: checked after the substep
            y0 = y
            ft0 = ft

            if not engaged:
                # clutch open: the motor runs unloaded, the spool follows the tendon
                vm = (m * vm + dt * fsu) / (m + dt * c_v)
                mx += vm * dt
                v = -(ft - sd) / bsd if ft > sd else 0.0
            # spool: M dv/dt = F_stall (u - v/v_max) - L(v), implicit in the emf term
            elif jammed:
                v = 0.0
            elif v > 0.0:
                vn = (m * v + dt * (fsu - ft)) / (m + dt * c_v)
                # through zero, or slowing inside the stick band: stop; the stiction
                # test at rest decides the next substep
                v = 0.0 if vn < v_stick and vn < v else vn
            elif v < 0.0:
                load = eta * (ft - fbd) if ft > fbd else 0.0
                vn = (m * v + dt * (fsu - load)) / (m + dt * c_v)
                v = 0.0 if vn > -v_stick and vn > v else vn
            else:
                net = fsu - ft
                if net > 0.0:
                    v = dt * net / (m + dt * c_v)
                else:
                    net = fsu - (eta * (ft - fbd) if ft > fbd else 0.0)
                    if net < 0.0:
                        v = dt * net / (m + dt * c_v)
            x0 = x
            x += v * dt
            if x <= 0.0:
                x = 0.0
                if v < 0.0:
                    v = 0.0
            elif x >= travel:
                x = travel
                if v > 0.0:
                    v = 0.0
            if engaged:
                mx += x - x0

            # hand: F_t(x, y) = F_s(y) + F_d(ydot), implicit in y.
            # F_net(y) = a - k y is the force left for the dampers.
            if x >= y:
                k = ks + kh
                a = pre + ks * x - flex
            else:
                k = kh
                a = pre - flex
            if a - k * y > bh_vc and bs > 0.0:
                yn = (bsum * y + dt * (a + bs_vc)) / (bsum + dt * k)
            else:
                yn = (bh * y + dt * a) / (bh + dt * k)
            if yn < ymin:
                yn = ymin
            elif yn > ymax:
                yn = ymax
            y = yn

            ft = pre + ks * (x - y) if x > y else pre
            if ft > peak:
                peak = ft
            if still and v == 0.0 and x == x0 and y == y0 and ft == ft0 \
                    and tn - t == step_us and (t < spike_end) == (tn < spike_end):
                # at rest: a whole substep changed nothing, so every whole substep up to
                # the next conversion, the spike's end or t_end would repeat it exactly
                # (the same state, dt and forces in): skip to the last of them
                lim = t_end if t_end < nc else nc
                if tn < spike_end < lim:
                    lim = spike_end
                lim -= lim % step_us
                if lim > tn:
                    tn = lim
            t = tn
            if t == nc:
                self._sample(ft)
                nc += period

        self._t = t
        self._x = x
        self._v = v
        self._mx = mx
        self._vm = vm
        self._y = y
        self._ft = ft
        self._peak = peak
        self._next_conv = nc

    # ----------------------------------------------------------------- internals

    def _sample(self, force_n: float) -> None:
        p = self.params
        noise = self._rng.gauss(0.0, p.noise_counts) if p.noise_counts > 0.0 else 0.0
        raw = math.floor(p.offset_counts + p.counts_per_n * force_n + noise + 0.5)
        if raw > HX711_MAX:
            raw = HX711_MAX
        elif raw < HX711_MIN:
            raw = HX711_MIN
        self._conversions += 1
        self._conv_value = raw
        # the noise is drawn even while silent, so faults do not shift the RNG stream
        if self._lc_fault != "silent":
            self._conv_new = True

    def _raw_counts(self) -> int:
        return self._enc_sign * math.floor(self._mx * self.params.counts_per_mm + 0.5)

    def _tension(self, x: float, y: float) -> float:
        p = self.params
        return p.pretension_n + p.tendon_k_n_per_mm * (x - y) if x > y else p.pretension_n

    def _update_flex0(self) -> None:
        p = self.params
        self._flex0 = p.tone_n - self._open * p.max_effort_n + self._close * p.max_close_effort_n


def _benchmark(seconds: float = 60.0) -> None:
    """60 s with a 0.5 Hz full-duty square wave, advanced in 1 ms calls."""
    import time

    plant = Plant(PlantParams(), seed=1)
    n = int(seconds * 1000)
    polled = 0
    c0 = time.process_time()
    for i in range(1, n + 1):
        if i % 1000 == 1:
            plant.set_duty(1000 if (i // 2000) % 2 == 0 else -1000)
        plant.advance(i * 1000)
        if plant.poll_conversion() is not None:
            polled += 1
    cpu = time.process_time() - c0
    print(
        f"simulated {seconds:.0f} s in {cpu:.3f} s CPU ({n} advance calls, "
        f"{polled} conversions), peak {plant.peak_tension_n:.1f} N"
    )
    plant = Plant(PlantParams(), seed=1)
    c0 = time.process_time()
    for i in range(1, int(seconds * 250) + 1):  # 4 ms calls, as the harness might
        if i % 250 == 1:
            plant.set_duty(1000 if (i // 500) % 2 == 0 else -1000)
        plant.advance(i * 4000)
        plant.poll_conversion()
    print(f"same with 4 ms advance calls: {time.process_time() - c0:.3f} s CPU")


if __name__ == "__main__":
    _benchmark()
