from fakeboard import raises

from core import faults
from core.config import DEFAULTS
from core.pid import PID
from core.safety import Safety
from core.tendon import Tendon

CPM = 200.0  # encoder counts per mm in these cases
CPN = 1000.0  # load-cell counts per N in these cases


def test_pid_no_derivative_kick_on_setpoint_step():
    p = PID(1.0, 0.0, 10.0, 0.01, -100, 100)
    p.reset(0)
    assert p.step(5, 0) == 5  # a setpoint step moves only P
    assert p.step(5, 1) == -100  # a move of the measurement moves D (1000: clamped)
    assert p.step(5, 1) == 4


def test_pid_clamps_and_does_not_wind_up():
    p = PID(10.0, 100.0, 0.0, 0.01, -100, 100)
    p.reset(0)
    for _ in range(500):
        assert p.step(50, 0) == 100
    # saturated for 5 s: the integral must not have grown past the clamp
    u = p.step(0, 1)
    assert u < 0, u
    raises(ValueError, PID, 1, 1, 1, 0.0, -1, 1)


def test_pid_output_truncates_towards_zero_like_int():
    p = PID(0.25, 0.0, 0.0, 0.01, -100, 100)
    assert p.step(7, 0) == 1 and p.step(-7, 0) == -1  # +-1.75


def test_pid_integral_removes_steady_error():
    p = PID(0.02, 0.2, 0.0, 0.01, -1000, 1000)  # gains per 0.01 of y: y passed as an int
    y = 0.0
    for _ in range(3000):
        u = p.step(1000, round(y * 100))
        y += 0.01 * (u - 5.0 * y)  # plant with a load: needs u = 5 y at rest
    assert abs(y - 10.0) < 0.05, y


def test_tendon_off_at_home_and_forbid_retract():
    t = Tendon(200.0, 20.0, 100, 300.0, 600.0, 4.0)
    t.zero_here(1000)
    assert t.measure(1000) == 0
    assert t.step() == 0  # released at home: motor off, not pushing the stop
    assert t.measure(1060) == 60 and t.step() == 0  # 0.3 mm: still home
    assert t.measure(1061) == 61 and t.step() < 0  # beyond: driven home
    t.set_share(1000)
    assert t.target == 4000  # counts: 20 mm
    assert t.step() > 0
    assert t.step(max_duty=0) <= 0
    t.set_share(3000)
    assert t.target == 4000
    t.set_share(500)
    assert t.target == 2000
    raises(ValueError, Tendon, 200.0, 0.0, 100, 1, 1, 1)


def test_tendon_pid_gains_are_per_mm():
    """300 permille per mm of error: 5 mm short (1000 counts) saturates, 1 mm gives 300."""
    t = Tendon(200.0, 20.0, 100, 300.0, 0.0, 0.0)
    t.zero_here(0)
    t.set_share(500)  # 10 mm
    t.measure(1800)
    assert t.step() == 300
    t.measure(1000)
    assert t.step() == 1000


def _safety(**kw):
    cfg = dict(DEFAULTS)
    cfg["loadcell_counts_per_n"] = CPN
    cfg.update(kw)
    return Safety(cfg, CPM), cfg


class _Noise:
    """Conversions with a live HX711's few counts of noise (identical ones are a fault)."""

    def __init__(self):
        self.s = 7

    def raw(self, newtons, cpn=CPN):
        self.s = (self.s * 1103515245 + 12345) & 0x7FFFFFFF
        return int(newtons * cpn) + self.s % 21 - 10


def _run(s, noise, periods, newtons=0.0, duty=0, dx=0.0, error=0.0, x=0.0, emg_age=None,
         emg_needed=False, button=False):
    """periods control periods of 10 ms, a conversion in every one; dx, error, x in mm."""
    dx, error, x = round(dx * CPM), round(error * CPM), round(x * CPM)
    for _ in range(periods):
        s.loadcell_sample(noise.raw(newtons), 0)
        s.check(10000, duty, dx, error, x, emg_age, emg_needed, button)


def test_soft_limit_blocks_retraction_only():
    s, cfg = _safety()
    n = _Noise()
    s.loadcell_sample(n.raw(65), 0)
    assert not s.safe()
    assert s.max_duty() == 0
    s.loadcell_sample(n.raw(30), 0)
    assert s.max_duty() == 1000


def test_no_retraction_before_the_first_conversion():
    s, cfg = _safety()
    assert s.max_duty() == 0  # no force sensing yet: nothing may pull
    s.loadcell_sample(_Noise().raw(1), 0)
    assert s.max_duty() == 1000


def test_hard_limit_trips_and_clears_after_hold():
    s, cfg = _safety()
    n = _Noise()
    s.loadcell_sample(n.raw(80), 0)
    assert s.active & faults.FORCE_HARD and s.safe()
    _run(s, n, 49, newtons=20.0)  # below half the soft limit for 490 ms: still held
    assert s.safe()
    _run(s, n, 2, newtons=20.0)
    assert not s.active & faults.FORCE_HARD
    s.loadcell_sample(n.raw(80), 0)
    _run(s, n, 100, newtons=40.0)  # above half the soft limit: the hard fault holds
    assert s.active & faults.FORCE_HARD


def test_non_numeric_and_saturated_cell_are_range_faults():
    for bad in (None, "12", 1.5, float("nan"), 0x7FFFFF, -0x800000):
        s, cfg = _safety()
        assert s.loadcell_sample(bad, 0) is False
        assert s.active & faults.LOADCELL_RANGE, bad
        assert s.max_duty() == 0
    s, cfg = _safety()
    assert s.loadcell_sample(-40000, 0) is False  # -40 N: pushing rope
    assert s.active & faults.LOADCELL_RANGE


def test_silent_cell_after_timeout():
    s, cfg = _safety()
    s.loadcell_sample(0, 0)
    for _ in range(7):  # the period that read it (age 0), then 60 ms without one: not yet
        s.check(10000, 0, 0, 0, 0, 0, False, False)
    assert not s.active & faults.LOADCELL_SILENT
    s.check(1, 0, 0, 0, 0, 0, False, False)
    assert s.active & faults.LOADCELL_SILENT


def test_silent_cell_stays_a_fault_past_the_tick_wrap():
    """Ages are counters, not tick differences: a cell silent for an hour (the 2**30 us
    tick wraps at 17.9 min, its half at 9 min) is still silent."""
    s, cfg = _safety()
    s.loadcell_sample(0, 0)
    s.check(100000, 0, 0, 0, 0, None, False, False)  # the period that read it
    for _ in range(36000):  # one hour, in 100 ms periods
        s.check(100000, 0, 0, 0, 0, None, False, False)
        if not s.active & faults.LOADCELL_SILENT:
            break
    assert s.active & faults.LOADCELL_SILENT and s.safe()


def test_identical_conversions_latch_a_stuck_cell():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 100, newtons=10.0, x=20.0)  # holding the hand open, taut
    assert not s.active
    for _ in range(cfg["loadcell_stuck_reads"] - 1):
        s.loadcell_sample(10000, 0)
    assert not s.active & faults.LOADCELL_STUCK
    s.loadcell_sample(10000, 0)
    assert s.active & faults.LOADCELL_STUCK and s.safe()
    _run(s, n, 1000, newtons=10.0, x=20.0)  # readings move again: latched all the same
    assert s.active & faults.LOADCELL_STUCK


def test_retraction_without_force_change_latches_a_stuck_cell():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 10, newtons=0.5)  # at home, slack
    x = 0.0
    while x < cfg["stroke_mm"]:  # pulled to the full stroke, the reading never moved
        x += 0.15
        _run(s, n, 1, newtons=0.5, duty=800, dx=0.15, error=5.0, x=x)
    assert s.active & faults.LOADCELL_STUCK
    s2, cfg = _safety()
    _run(s2, n, 10, newtons=0.5)
    x = 0.0
    while x < cfg["stroke_mm"] - 2.0:  # slack over a wide object most of the way ...
        x += 0.15
        _run(s2, n, 1, newtons=0.5, duty=800, dx=0.15, error=5.0, x=x)
    while x < cfg["stroke_mm"]:  # ... then the hand pulls back: healthy
        x += 0.15
        _run(s2, n, 1, newtons=0.5 + 5.0 * (x - cfg["stroke_mm"] + 2.0), duty=800, dx=0.15,
             error=5.0, x=x)
    assert not s2.active, faults.names(s2.active)


def test_stall_needs_drive_error_and_no_motion_for_stall_ms():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 29, newtons=10.0, duty=800, error=5.0, x=5.0)
    assert not s.active & faults.STALL
    _run(s, n, 2, newtons=10.0, duty=800, error=5.0, x=5.0)
    assert s.active & faults.STALL and not s.active & faults.ENCODER
    s2, cfg = _safety()
    _run(s2, n, 100, newtons=10.0, duty=800, error=0.2, x=5.0)  # holding at the target
    assert not s2.active & faults.STALL


def test_stall_speed_in_counts_of_the_real_encoder():
    """stall_speed_mm_s 0.5 on the 200.5 counts/mm drive train: a count per 10 ms period
    (0.499 mm/s, a quadrature count dithering on an edge) is still, two are motion."""
    from core import mechanics

    for per_period, stalls in ((1, True), (2, False)):
        cfg = dict(DEFAULTS, loadcell_counts_per_n=CPN)
        s = Safety(cfg, mechanics.COUNTS_PER_MM)
        n = _Noise()
        for k in range(40):
            s.loadcell_sample(n.raw(10.0), 0)
            dx = per_period if per_period == 2 else (1 if k % 2 else -1)
            s.check(10000, 800, dx, 1000, 1000, None, False, False)
        assert bool(s.active & faults.STALL) == stalls, (per_period, faults.names(s.active))


def test_still_encoder_while_the_force_moves_is_an_encoder_fault():
    """Driven, no count, but the tension climbs: the tendon moves and the encoder does
    not see it (a stuck encoder, not a jam)."""
    s, cfg = _safety()
    n = _Noise()
    f = 5.0
    for _ in range(40):
        f += 0.5
        _run(s, n, 1, newtons=f, duty=1000, error=10.0, x=2.0)
    assert s.active & faults.ENCODER and s.safe()
    assert not s.active & faults.STALL


def test_motion_against_the_command_is_an_encoder_fault():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 5, newtons=2.0, duty=1000, dx=-0.15, error=10.0, x=1.0)
    assert not s.active & faults.ENCODER  # 0.75 mm the wrong way: not yet
    _run(s, n, 3, newtons=2.0, duty=1000, dx=-0.15, error=10.0, x=1.0)
    assert s.active & faults.ENCODER
    _run(s, n, 1000, newtons=2.0)
    assert s.active & faults.ENCODER  # latched


def test_button_held_too_long_is_a_fault_that_clears_on_release():
    s, cfg = _safety(button_max_ms=2000)
    n = _Noise()
    _run(s, n, 200, newtons=2.0, button=True)
    assert not s.active & faults.BUTTON_STUCK
    _run(s, n, 2, newtons=2.0, button=True)
    assert s.active & faults.BUTTON_STUCK and s.safe()
    _run(s, n, 100, newtons=2.0, button=True)
    assert s.active & faults.BUTTON_STUCK
    _run(s, n, 51, newtons=2.0)
    assert not s.active & faults.BUTTON_STUCK


def test_emg_timeout_and_settle():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 1, emg_age=100000, emg_needed=True)
    assert not s.active & faults.EMG_TIMEOUT
    _run(s, n, 1, emg_age=100001, emg_needed=True)
    assert s.active & faults.EMG_TIMEOUT
    _run(s, n, 49, emg_age=5000, emg_needed=True)  # not yet settled
    assert s.active & faults.EMG_TIMEOUT
    _run(s, n, 1, emg_age=5000, emg_needed=True)
    assert not s.active & faults.EMG_TIMEOUT
    _run(s, n, 1, emg_age=None, emg_needed=False)  # not needed (button mode): no fault
    assert not s.active & faults.EMG_TIMEOUT


def test_emg_frame_rate_off_50_hz_is_a_fault():
    """Frames at 100 Hz (or 25 Hz) make the 0.5 s median window and the features the
    forest was trained on mean something else: EMG_RATE, until a window is back in range."""
    for per_period, ok in ((1, False), (0.5, True), (0.25, False)):  # 100, 50, 25 Hz
        s, cfg = _safety()
        n = _Noise()
        acc = 0.0
        for _ in range(150):
            acc += per_period
            s.frames(int(acc))
            acc -= int(acc)
            _run(s, n, 1, emg_age=5000, emg_needed=True)
        assert bool(s.active & faults.EMG_RATE) != ok, (per_period, faults.names(s.active))
    s, cfg = _safety()
    for _ in range(110):  # too fast, then back to 50 Hz: clears after a good window
        s.frames(1)
        _run(s, n, 1, emg_age=5000, emg_needed=True)
    assert s.active & faults.EMG_RATE
    for k in range(300):
        s.frames(k % 2)
        _run(s, n, 1, emg_age=5000, emg_needed=True)
    assert not s.active & faults.EMG_RATE


def test_uncommanded_retraction_is_an_encoder_fault_commanded_slow_motion_is_not():
    s, cfg = _safety()
    n = _Noise()
    _run(s, n, 50, newtons=5.0, duty=300, dx=0.05, error=2.0, x=3.0)  # gently, commanded
    _run(s, n, 20, newtons=5.0, duty=-50, dx=0.0, error=0.0, x=3.0)  # holding
    _run(s, n, 10, newtons=5.0, duty=0, dx=0.1, error=0.0, x=3.0)  # coasting out
    assert not s.active & faults.ENCODER, faults.names(s.active)
    s2, cfg = _safety()
    # slack (1 N, below slack_n): at 5 N at x 0 the taut-at-home rule would answer first
    _run(s2, n, 40, newtons=1.0, duty=0, dx=0.0, x=0.0)  # idle ...
    assert not s2.active
    _run(s2, n, 12, newtons=1.0, duty=0, dx=0.1, x=1.0)  # ... and it retracts by itself
    assert s2.active == faults.ENCODER, faults.names(s2.active)


def test_a_taut_tendon_at_the_home_count_is_an_encoder_fault():
    """A count that says home while the cable pulls is a count that lies (it slipped or froze
    during a retraction): holding on to it would let the next retraction overshoot."""
    s, cfg = _safety()
    n = _Noise()
    confirm = cfg["release_confirm_ms"] // 10
    _run(s, n, confirm - 2, newtons=cfg["slack_n"] + 3.0)
    assert not s.active
    _run(s, n, 1, newtons=0.0)  # slack for a moment: the wait starts again
    _run(s, n, confirm - 2, newtons=cfg["slack_n"] + 3.0)
    assert not s.active
    _run(s, n, 4, newtons=cfg["slack_n"] + 3.0)
    assert s.active & faults.ENCODER and s.safe()
