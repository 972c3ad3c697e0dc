"""Review of issue 9 (REVIEW9.md): the red-team review's emulator scenarios, each the
rule it now pins (every one failed on the reviewed code, 4649ec1)."""

from __future__ import annotations

import pytest

from hil import faults as matrix
from hil.faults import Fault


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> matrix.Bench:
    return matrix.Bench(tmp_path_factory.mktemp("review9"))


def _run(bench, f, k, setup=None):
    rig = bench.rig(f, k)
    if setup is not None:
        setup(rig)
    at = matrix.at_open(bench) if f.mode == "emg" else f.at_s
    if f.mode == "button" and f.hold:
        rig.at(matrix.PRESS_S, matrix._press)
        rig.at(f.release_s if f.release_s is not None else f.run_s - 2.5, matrix._release)
    if f.boot and at == 0.0:
        f.inject(rig)
    else:
        rig.at(at, f.inject)
    res = rig.run(max(f.run_s, at + 4.5))
    return res, matrix.judge(f, res, rig, at)


def test_boot_calibration_with_an_encoder_stuck_from_power_on_ends_with_the_hand_free(bench):
    """DEFECT (H1, single fault): calibrate_at_boot with the encoder cable broken. The
    calibration pulls to 30 N (the tendon 12 mm out), sees 0 mm, aborts 'stroke too short',
    and the return home is the PID's (x already reads 0): motor off, the gearbox holds the
    hand open at 30 N for ever, no fault raised (measured: 11.8 mm, hand 8.9 mm, 30.2 N)."""
    f = Fault("calibration at boot, encoder stuck from power-on", "hand held open",
              lambda r: r.plant.encoder_stuck(True), "", at_s=0.0, boot=True, hold=False,
              cfg={"calibrate_at_boot": True}, run_s=10.0)
    res, row = _run(bench, f, 101)
    assert row.ok and row.force_n < matrix.SLACK_N, (row.why, row.x_mm, row.force_n)


def test_emulated_watchdog_resets_a_loop_that_stops_feeding_it_without_the_cost_model(bench):
    """DEFECT (emulator kinder than the board): with cost_factor 0 (what make test runs) the
    rig clamps the last feed to `t_ref - timeout` and only resets when a sync's time is
    past that, which never happens when computation takes no time: a loop that keeps
    running but stops feeding the watchdog is never reset. Only a hang (no sync) is.
    With the cost model the same firmware is reset (after ~1 s)."""
    f = Fault("loop stops feeding the watchdog", "-", lambda r: None, "", at_s=2.0,
              hold=False, run_s=6.0)
    res, _ = _run(bench, f, 102, lambda rig: setattr(rig, "wdt_stops_s", 2.0))
    assert res.resets, "a watchdog that is never fed did not reset the board"


def test_emg_rate_is_not_a_fault_on_a_link_that_loses_one_notification_in_ten(bench):
    """DEFECT (false positive): with 45 ms connection intervals and 10 % of the Myo's
    notifications lost (a busy 2.4 GHz band), 1 s windows hold 41..49 frames, and a window
    dips below the 40 the rate check wants: EMG_RATE, the hand released in normal use
    (seen ~1.3 s after the stream starts, at cost 0 and at cost 50 alike)."""
    def setup(rig):
        rig.myo.interval_us = 45000
        rig.myo.drop_p = 0.1
    f = Fault("EMG, 45 ms bursts, 10 % loss", "-", lambda r: None, "", mode="emg", run_s=40.0)
    res, _ = _run(bench, f, 103, setup)
    tel = res.telemetry
    from core import faults as codes
    rate = (tel["faults"].astype(int) & codes.EMG_RATE) != 0
    assert not rate.any(), f"EMG_RATE at {tel['t_us'][rate][0] / 1e6:.2f} s"


def test_loadcell_timeout_at_the_schema_minimum_does_not_fault_in_normal_use():
    """DEFECT (false positive by configuration): loadcell_timeout_ms = 20 passes the schema;
    with the cost model on (the ESP32-S3's step times) a healthy HX711 is declared silent
    about once a second while the button is held: the hand is released mid-use."""
    import tempfile
    from pathlib import Path

    b = matrix.Bench(Path(tempfile.mkdtemp(prefix="r9lc")), cost=62.0)
    f = Fault("normal use, loadcell_timeout_ms at the schema's least", "-", lambda r: None,
              "", run_s=8.0, cfg={"loadcell_timeout_ms": 35})
    res, _ = _run(b, f, 104)
    silent = [ln for ln in res.console if "FAULT LOADCELL_SILENT" in ln]
    # the one at boot, before the tare, and not once a second as before; nor after a
    # period the loop was late for (tests/test_late_period.py)
    assert len(silent) == 1, silent


def test_a_short_link_stall_is_not_also_an_emg_rate_fault(bench):
    """DEFECT (false positive): a 0.3 s Myo link stall (interference) is an EMG_TIMEOUT, as
    it should be; the notifications queued meanwhile then arrive in one burst, the next 1 s
    window counts more than 60 frames, and EMG_RATE keeps the device safe for another
    window after the link is back (seen at cost 0; at cost 50 in the matrix's own 3 s
    stall row)."""
    def stall(r):
        r.myo.stall(r.plant.t_us, 0.3)
    f = Fault("Myo stall 0.3 s", "-", stall, "EMG_TIMEOUT", mode="emg", run_s=12.0)
    res, row = _run(bench, f, 105)
    assert row.ok, row.why
    assert "EMG_RATE" not in row.raised, row.raised
