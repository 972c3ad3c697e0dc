"""The emulated physical world: motor, tendon, spastic hand, HX711 load cell, encoder."""

import statistics

import pytest

from hil.plant import HX711_MAX, Plant, PlantParams

MS = 1000
S = 1_000_000


def run(plant: Plant, duty: int, seconds: float, step_us: int = MS) -> list[tuple]:
    """Hold `duty` for `seconds`; returns (t_us, x, y, tension, v) after every step."""
    plant.set_duty(duty)
    out = []
    end = plant.t_us + int(seconds * S)
    while plant.t_us < end:
        plant.advance(min(end, plant.t_us + step_us))
        out.append((plant.t_us, plant.x_mm, plant.hand_mm, plant.tension_n, plant.v_mm_s))
    return out


def conversions(plant: Plant, seconds: float, step_us: int = MS) -> list[tuple[int, int, float]]:
    """Poll the HX711 after every step: (t_us, raw, tension) for each new conversion."""
    out = []
    end = plant.t_us + int(seconds * S)
    while plant.t_us < end:
        plant.advance(min(end, plant.t_us + step_us))
        raw = plant.poll_conversion()
        if raw is not None:
            out.append((plant.t_us, raw, plant.tension_n))
    return out


def free_hand() -> PlantParams:
    """A hand with no tone that opens itself far ahead of the tendon (slack tendon)."""
    return PlantParams(spasticity=0.0, tone_base_n=0.0, max_effort_n=200.0)


def held_hand(max_mm: float = 3.0) -> PlantParams:
    """A hand that cannot open beyond max_mm: the tendon pulls against it."""
    return PlantParams(hand_max_mm=max_mm)


# ------------------------------------------------------------------- motor


def test_no_load_speed_at_full_and_half_duty():
    p = Plant(free_hand(), seed=1)
    p.set_effort(1.0, 0.0)
    run(p, 0, 1.0)
    assert p.hand_mm == pytest.approx(p.params.hand_max_mm)
    for duty, v_expect in ((1000, 15.0), (500, 7.5)):
        p2 = Plant(free_hand(), seed=1)
        p2.set_effort(1.0, 0.0)
        run(p2, 0, 1.0)
        trace = run(p2, duty, 1.5)
        t0, x0 = trace[199][0], trace[199][1]  # after 8 time constants
        t1, x1 = trace[-1][0], trace[-1][1]
        speed = (x1 - x0) / ((t1 - t0) / S)
        assert speed == pytest.approx(v_expect, rel=0.02)
        assert max(r[3] for r in trace) < 1.0  # slack: pretension only
    p3 = Plant(free_hand(), seed=1)
    p3.set_effort(1.0, 0.0)
    run(p3, 0, 1.0)
    trace = run(p3, -1000, 0.5)
    assert p3.x_mm == 0.0 and all(r[1] == 0.0 for r in trace)  # at the stop, never below


def test_motor_first_order_lag():
    p = Plant(free_hand(), seed=1)
    p.set_effort(1.0, 0.0)
    run(p, 0, 1.0)
    trace = run(p, 1000, 0.2)
    v_tau = trace[24][4]  # 25 ms after the step
    assert 0.55 * 15.0 < v_tau < 0.70 * 15.0
    assert trace[-1][4] == pytest.approx(15.0 * (1 - 0.5 / 80.0), rel=0.01)


def test_stall_force_against_held_hand():
    for duty, f in ((1000, 80.0), (500, 40.0)):
        p = Plant(held_hand(3.0), seed=1)
        trace = run(p, duty, 5.0)
        assert p.tension_n == pytest.approx(f, abs=0.5)
        assert abs(p.v_mm_s) < 0.05
        assert p.peak_tension_n < f + 2.0
        assert p.hand_mm == pytest.approx(3.0)
        assert p.x_mm == pytest.approx(3.0 + (f - 0.5) / 10.0, abs=0.1)
        assert max(r[1] for r in trace) < p.params.travel_mm


def test_end_stops_respected():
    p = Plant(PlantParams(spasticity=0.0, hand_k_n_per_mm=1.0), seed=1)
    trace = run(p, 1000, 6.0)
    assert max(r[1] for r in trace) == p.params.travel_mm
    assert p.x_mm == p.params.travel_mm and p.v_mm_s == 0.0
    # the motor pushes on the stop, the tendon only sees the hand
    assert p.tension_n < 40.0
    trace = run(p, -1000, 4.0)
    assert min(r[1] for r in trace) == 0.0
    assert p.x_mm == 0.0


def test_idle_gearbox_holds_below_backdrive_threshold():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 1.5)
    run(p, 0, 0.5)
    x_hold = p.x_mm
    f = p.tension_n
    assert 15.0 < f < p.params.backdrive_threshold_n
    run(p, 0, 10.0)
    assert p.x_mm == x_hold  # no creep at all below 40 N
    assert p.tension_n == pytest.approx(f, abs=0.1)


def test_idle_gearbox_backdrives_above_threshold_coasting():
    """Duty 0 coasts (no back-EMF braking): above the threshold the hand back-drives the
    train against its friction alone, at a speed set by the excess tension."""
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 1.5)
    run(p, 0, 0.5)
    x0 = p.x_mm
    p.set_effort(0.0, 1.0)  # voluntary closing: +30 N flexion
    trace = run(p, 0, 20.0)
    assert max(r[3] for r in trace) > p.params.backdrive_threshold_n + 5.0
    assert p.x_mm < x0 - 2.0  # it does give way
    drag = p.params.coast_drag * p.params.f_stall_n / p.params.v_max_mm_s
    excess = max(r[3] for r in trace) - p.params.backdrive_threshold_n
    fastest = max(-r[4] for r in trace)
    assert fastest <= p.params.backdrive_efficiency * excess / drag + 0.5  # friction-bound
    # until the tension is back near the threshold: then it (nearly) holds again
    assert p.tension_n < p.params.backdrive_threshold_n + 1.0
    x1 = p.x_mm
    run(p, 0, 5.0)
    assert x1 - 0.25 < p.x_mm <= x1


def test_hand_closes_when_motor_extends():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 2.0)
    assert p.hand_mm > 10.0
    run(p, -1000, 3.0)
    assert p.x_mm == 0.0
    assert p.hand_mm < 0.05
    assert p.tension_n == pytest.approx(p.params.pretension_n)


def test_motor_releases_faster_than_it_opens_under_tension():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 2.0)
    trace = run(p, -1000, 0.5)
    assert min(r[4] for r in trace) == pytest.approx(-15.0, abs=1.5)


# ------------------------------------------------------------------- tendon and hand


def test_slack_tendon_gives_pretension_only():
    p = Plant(PlantParams(), seed=1)
    trace = run(p, 0, 1.0)
    assert all(r[3] == pytest.approx(0.5) for r in trace)
    p.set_effort(1.0, 0.0)  # the subject opens a little on their own
    trace = run(p, 0, 2.0)
    y_free = (0.5 + 15.0 - p.params.tone_n) / p.params.hand_k_n_per_mm
    assert p.hand_free_mm == pytest.approx(y_free)
    assert p.hand_mm == pytest.approx(y_free, abs=0.01)
    assert max(r[3] for r in trace) == pytest.approx(0.5)
    # retracting inside the slack costs nothing, taking up the slack does
    trace = run(p, 300, 0.5)
    assert p.x_mm < y_free and max(r[3] for r in trace) == pytest.approx(0.5)
    trace = run(p, 300, 2.0)
    assert p.x_mm > y_free and p.tension_n > 5.0


def test_tension_continuous_when_hand_catches_the_tendon():
    p = Plant(PlantParams(max_effort_n=100.0), seed=1)
    run(p, 1000, 0.4)
    p.set_effort(1.0, 0.0)  # the hand opens itself far beyond the tendon
    run(p, 0, 5.0)
    assert p.hand_mm == pytest.approx(p.params.hand_max_mm) and p.tension_n == 0.5
    p.set_effort(0.0, 0.0)  # and snaps shut onto it
    trace = run(p, 0, 1.0)
    steps = [abs(b[3] - a[3]) for a, b in zip(trace, trace[1:], strict=False)]
    assert max(steps) < 1.0
    prm = p.params
    y = (prm.pretension_n + 10.0 * p.x_mm - prm.tone_n) / 12.5  # quasi-static, taut
    assert p.hand_mm == pytest.approx(y, abs=0.01)
    assert p.tension_n == pytest.approx(0.5 + 10.0 * (p.x_mm - y), abs=0.1)
    assert p.tension_n == pytest.approx(max(r[3] for r in trace), abs=0.1)  # no overshoot


def test_higher_spasticity_higher_peak_tension():
    def peak(mas: float, **kw) -> float:
        p = Plant(PlantParams(spasticity=mas, **kw), seed=1)
        run(p, 1000, 1.5)
        return p.peak_tension_n

    peaks = [peak(m) for m in (0.0, 1.0, 2.0, 3.0, 4.0)]
    assert peaks == sorted(peaks) and peaks[-1] > peaks[0] + 5.0
    # the velocity-dependent catch alone (same tone) also raises the peak
    assert peak(3.0, tone_per_mas_n=0.0) > peak(0.0, tone_per_mas_n=0.0) + 3.0
    # and it is velocity dependent: a slow opening barely sees it
    slow = []
    for mas in (0.0, 3.0):
        p = Plant(PlantParams(spasticity=mas, tone_per_mas_n=0.0), seed=1)
        run(p, 150, 8.0)
        slow.append(p.peak_tension_n)
    assert slow[1] - slow[0] < 1.0


def test_default_opening_forces_are_plausible():
    p = Plant(PlantParams(), seed=1)  # MAS 2
    trace = run(p, 1000, 6.0)
    assert 45.0 < p.peak_tension_n < 80.0
    assert max(r[3] for r in trace) == p.peak_tension_n


def test_force_spike_raises_measured_force():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 0.9)
    run(p, 0, 0.5)
    before = statistics.mean(c[1] for c in conversions(p, 0.2))
    f0 = p.tension_n
    p.force_spike(10.0, 300 * MS)
    during = conversions(p, 0.3)
    after = conversions(p, 0.5)
    cpn = p.params.counts_per_n
    rise = (during[-1][1] - before) / cpn
    assert rise == pytest.approx(10.0 * 10.0 / 12.5, abs=0.5)  # via the series spring
    assert after[-1][1] == pytest.approx(before, abs=0.2 * cpn)
    assert p.peak_tension_n > f0 + 7.0


def test_object_grasp_hold_release():
    p = Plant(PlantParams(), seed=1)
    assert p.grasp_object(10.0) is False  # closed hand: cannot put it in
    run(p, 1000, 2.0)
    assert p.grasp_object(10.0) is True
    assert not p.holding  # the tendon holds the hand open around it
    run(p, -1000, 2.0)
    assert p.hand_mm == pytest.approx(10.0)
    assert p.holding and p.grip_n > 20.0
    p.set_effort(1.0, 0.0)  # subject's own opening effort is weaker than the tone
    run(p, 0, 0.5)
    assert p.holding
    p.set_effort(0.0, 0.0)
    p.release_object()
    assert not p.holding
    run(p, 0, 1.0)
    assert p.hand_mm < 0.05


# ------------------------------------------------------------------- load cell


def test_hx711_rate_80_per_second():
    p = Plant(PlantParams(), seed=3)
    conv = conversions(p, 10.0)
    assert len(conv) in (799, 800, 801)
    gaps = [b[0] - a[0] for a, b in zip(conv, conv[1:], strict=False)]
    assert all(12 * MS <= g <= 13 * MS for g in gaps)
    assert p.conversions == len(conv)
    # finer polling finds exactly the conversion instants
    p = Plant(PlantParams(), seed=3)
    conv = conversions(p, 2.0, step_us=100)
    assert {b[0] - a[0] for a, b in zip(conv, conv[1:], strict=False)} == {12_500}


def test_hx711_slow_polling_keeps_only_the_latest():
    p = Plant(PlantParams(), seed=3)
    conv = conversions(p, 1.0, step_us=50 * MS)
    assert len(conv) == 20
    assert p.conversions == 80


def test_hx711_counts_offset_plus_scale_times_force():
    prm = held_hand(3.0)
    p = Plant(prm, seed=5)
    run(p, 1000, 5.0)
    conv = conversions(p, 5.0)
    assert p.tension_n == pytest.approx(80.0, abs=0.1)
    resid = [raw - (prm.offset_counts + prm.counts_per_n * f) for _, raw, f in conv]
    assert len(resid) in (400, 401)
    assert abs(statistics.mean(resid)) < 4 * prm.noise_counts / 20
    assert statistics.stdev(resid) == pytest.approx(prm.noise_counts, rel=0.15)
    assert prm.counts_per_n == pytest.approx(21_898, rel=0.001)
    # and at rest, slack
    q = Plant(prm, seed=5)
    raws = [c[1] for c in conversions(q, 2.0)]
    assert statistics.mean(raws) == pytest.approx(
        prm.offset_counts + 0.5 * prm.counts_per_n, abs=4 * prm.noise_counts / 12
    )


def test_hx711_samples_the_force_at_its_instant():
    p = Plant(PlantParams(noise_counts=0.0), seed=2)
    p.set_duty(1000)
    for _ in range(60):  # force is rising fast while opening
        t = p.next_conversion_us
        p.advance(t)
        raw = p.poll_conversion()
        assert raw == round(p.params.offset_counts + p.params.counts_per_n * p.tension_n)
        assert p.poll_conversion() is None
        p.advance(t + 5 * MS)
        assert p.poll_conversion() is None


def test_hx711_saturation():
    p = Plant(PlantParams(), seed=1)
    p.loadcell_fault("saturated")
    conv = conversions(p, 1.0)
    assert len(conv) == 80 and all(c[1] == HX711_MAX for c in conv)
    p.loadcell_fault(None)
    conv = conversions(p, 0.5)
    assert all(c[1] < 200_000 for c in conv)
    # and the 24-bit range clamps a real overload
    q = Plant(held_hand(3.0), seed=1)
    q.params.counts_per_n = 200_000.0
    run(q, 1000, 3.0)
    conv = conversions(q, 0.5)
    assert all(c[1] == HX711_MAX for c in conv)


def test_hx711_silence():
    p = Plant(PlantParams(), seed=1)
    assert len(conversions(p, 0.5)) == 40
    p.advance(p.t_us + 20 * MS)  # a conversion is pending...
    p.loadcell_fault("silent")  # ...and is lost with the chip
    assert p.loadcell_silent and p.next_conversion_us is None
    assert conversions(p, 2.0) == []
    p.loadcell_fault(None)
    assert not p.loadcell_silent
    assert len(conversions(p, 1.0)) == 80
    with pytest.raises(ValueError):
        p.loadcell_fault("spike")


# ------------------------------------------------------------------- encoder, jam, button


def test_encoder_counts_and_stuck_fault():
    p = Plant(PlantParams(counts_per_mm=123.0), seed=1)
    run(p, 1000, 0.5)
    assert p.encoder_counts() == round(p.x_mm * 123.0)
    p.encoder_stuck()
    frozen = p.encoder_counts()
    x0 = p.x_mm
    run(p, 1000, 0.5)
    assert p.x_mm > x0 + 3.0
    assert p.encoder_counts() == frozen
    p.encoder_stuck(False)
    x1 = p.x_mm
    run(p, 1000, 0.2)
    assert p.encoder_counts() == frozen + round(p.x_mm * 123.0) - round(x1 * 123.0)


def test_motor_stall_fault():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 0.8)
    p.motor_stall()
    x0, c0 = p.x_mm, p.encoder_counts()
    forces = []
    for duty in (1000, -1000, 500):
        run(p, duty, 1.0)
        assert p.x_mm == x0 and p.encoder_counts() == c0 and p.v_mm_s == 0.0
        forces.append(p.tension_n)
    # the tendon sees whatever the hand pulls at the jam, not the motor
    prm = p.params
    flex = prm.tone_n
    y = (prm.pretension_n + prm.tendon_k_n_per_mm * x0 - flex) / (
        prm.tendon_k_n_per_mm + prm.hand_k_n_per_mm
    )
    f_static = prm.pretension_n + prm.tendon_k_n_per_mm * (x0 - y)
    assert forces == pytest.approx([f_static] * 3, abs=0.05)
    p.motor_stall(False)
    run(p, 1000, 0.5)
    assert p.x_mm > x0 + 2.0


def test_button_is_a_plain_attribute():
    p = Plant(PlantParams(), seed=1)
    assert p.button is False
    p.button = True
    p.advance(10 * MS)
    assert p.button is True


# ------------------------------------------------------------------- API, determinism


def test_same_seed_same_run_and_slicing_does_not_matter():
    def session(seed: int, step_us: int) -> tuple:
        p = Plant(PlantParams(), seed=seed)
        out = []
        for k in range(6):
            p.set_duty(1000 if k % 2 == 0 else -700)
            end = p.t_us + S
            while p.t_us < end:
                p.advance(min(end, p.t_us + step_us))
                raw = p.poll_conversion()
                if raw is not None:
                    out.append(raw)
        return out, p.x_mm, p.hand_mm, p.encoder_counts(), p.peak_tension_n

    a = session(7, MS)
    assert a == session(7, MS)
    assert a[1:] == session(7, 5 * MS)[1:]  # 1 ms grid either way
    assert a[0] != session(8, MS)[0]


def test_inputs_are_validated_and_clamped():
    p = Plant(PlantParams(), seed=1)
    p.set_duty(5000)
    assert p.duty == 1000
    p.set_duty(-5000)
    assert p.duty == -1000
    p.advance(10 * MS)
    with pytest.raises(ValueError):
        p.advance(5 * MS)
    p.set_effort(3.0, -1.0)
    assert p.hand_free_mm == pytest.approx((0.5 + 15.0 - p.params.tone_n) / 2.5)
    with pytest.raises(ValueError):
        PlantParams(spasticity=5.0)
    with pytest.raises(ValueError):
        PlantParams(substep_us=2000)


def test_open_clutch_lets_the_hand_pay_the_tendon_out():
    """Power-to-engage clutch open (no power, a reset, the release's second channel): the
    spool is free, the hand's tone closes it; the motor side keeps its own position."""
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 1.5)
    run(p, 0, 0.3)
    x_open, counts = p.x_mm, p.encoder_counts()
    assert x_open > 12.0 and p.tension_n > 20.0
    p.set_clutch(False)
    trace = run(p, 0, 1.0)
    assert p.x_mm < 0.5 and p.hand_mm < 0.5  # released within a second, no motor
    assert p.tension_n < p.params.spool_drag_n + 0.5
    assert p.encoder_counts() == counts  # the motor did not turn: the count is stale
    assert min(r[1] for r in trace) >= 0.0
    p.set_clutch(True)
    run(p, -400, 0.5)  # re-engaged: the motor drives the spool again
    assert p.encoder_counts() < counts


def test_coasting_motor_runs_on_where_braking_stopped_it():
    p = Plant(PlantParams(hand_k_n_per_mm=0.0, tone_base_n=0.0, spasticity=0.0), seed=1)
    run(p, 1000, 1.0)
    v0 = p.v_mm_s
    x0 = p.x_mm
    run(p, 0, 0.2)
    assert p.x_mm - x0 > 0.5 * v0 * 0.025  # more than a braked stop within tau_m


def test_loadcell_frozen_and_low_faults():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 0.5)
    p.loadcell_fault("frozen")
    vals = set()
    for _ in range(50):
        run(p, 1000, 0.0125)
        c = p.poll_conversion()
        if c is not None:
            vals.add(c)
    assert len(vals) == 1  # conversions keep coming, all the same
    p.loadcell_fault("low")
    run(p, 0, 0.05)
    assert p.poll_conversion() == 0


def test_encoder_reversed_counts_the_other_way():
    p = Plant(PlantParams(), seed=1)
    run(p, 1000, 0.5)
    c0 = p.encoder_counts()
    p.encoder_reversed(True)
    assert p.encoder_counts() == c0  # continuous at the swap
    run(p, 1000, 0.5)
    assert p.encoder_counts() < c0


def test_one_mechanical_description_drives_plant_and_boards():
    """The spool, encoder and gearbox of core/mechanics.py are what the plant models and
    what both boards count with (the board once said 80.2 counts/mm, the plant 200)."""
    from pathlib import Path

    from core import mechanics

    p = PlantParams()
    assert p.counts_per_mm == mechanics.COUNTS_PER_MM
    assert p.v_max_mm_s == pytest.approx(mechanics.NO_LOAD_MM_S)
    assert p.f_stall_n == pytest.approx(mechanics.STALL_FORCE_N)
    assert 14.0 < mechanics.NO_LOAD_MM_S < 16.0 and 75.0 < mechanics.STALL_FORCE_N < 85.0
    boards = Path(__file__).resolve().parents[1] / "firmware" / "boards"
    for board in ("esp32s3.py", "emu.py"):
        text = (boards / board).read_text()
        assert "COUNTS_PER_MM = mechanics.COUNTS_PER_MM" in text, board
