"""Review of issue 9 (REVIEW9.md): the defects the red-team review found, one case each,
each now the rule it pins (every one failed on the reviewed code, 4649ec1)."""
from fakeboard import FakeBoard, cfg, fresh

from core import config, faults
from core.app import App
from core.safety import Safety


class _StuckEncoder(FakeBoard):
    """The encoder cable broke before power-on: the count never changes, the tendon still
    moves (the load cell sees the hand's resistance grow with the real position)."""

    def encoder(self):
        return 0


def test_calibration_at_boot_with_a_stuck_encoder_does_not_hold_the_hand_open():
    """The boot calibration (was a defect): it pulls at calib_duty until calib_force_n; with the
    encoder stuck at home the stall/encoder checks see no position error (the tendon's
    target stays 0 while calibrating), the calibration aborts as 'stroke too short', and the
    return home (PID to x=0, already 'there') switches the motor off: the gearbox then holds
    the hand open at ~30 N with no fault, for ever."""
    b = _StuckEncoder(fresh("r9calib"))
    app = App(b, cfg(mode="button", calibrate_at_boot=True))
    app.run(until=1000)  # 10 s: homing, tare, calibration, its end
    assert app.calib is None
    assert b.x < 1.0 or app.safety.safe(), (b.x, faults.names(app.safety.active))
    app.run(until=1500)
    assert b.x < 1.0, "hand held open at %.1f mm, faults %s" % (
        b.x, faults.names(app.safety.active))


def _rate_fault(s):
    n = 7
    for _ in range(110):  # 100 frames/s: EMG_RATE
        s.frames(1)
        n = (n * 1103515245 + 12345) & 0x7FFFFFFF
        s.loadcell_sample(2000 + n % 21, 0)
        s.check(10000, 0, 0, 0, 0, 5000, True, False)
    assert s.active & faults.EMG_RATE
    return n


def test_emg_rate_fault_clears_once_emg_no_longer_drives():
    """(was a false latch) EMG_RATE clears only after a window back in range, and the
    window is only counted while EMG drives the tendon. Switch to button mode (or hold the
    button override, or the armband disconnects) and `_rate_ok` stays False for ever: the
    device is stuck in the safe state in button mode, where EMG does not matter at all."""
    c = dict(config.DEFAULTS)
    s = Safety(c, 200.0)
    n = _rate_fault(s)
    for _ in range(1000):  # 10 s in button mode: EMG not needed
        n = (n * 1103515245 + 12345) & 0x7FFFFFFF
        s.loadcell_sample(2000 + n % 21, 0)
        s.check(10000, 0, 0, 0, 0, None, False, False)
    assert not s.active & faults.EMG_RATE, faults.names(s.active)


def test_rehoming_after_a_clutch_drop_is_not_a_load_cell_fault():
    """(was a false fault) While homing the app reads the HX711 but does not hand the
    conversions to safety (no tare, no force yet), so every re-homing after the clutch was
    opened lasts longer than loadcell_timeout_ms and logs 'FAULT LOADCELL_SILENT' on a
    healthy load cell (the matrix's 'motor jammed' row shows STALL,LOADCELL_SILENT). The
    clinic's log then blames a sensor that works, and the resume is delayed."""
    b = FakeBoard(fresh("r9rehome"))
    app = App(b, cfg(mode="button"))
    app.run(until=100)
    b.pressed = True
    app.run(until=150)
    assert b.x > 5.0
    b.jammed = True  # the gear train jams with the hand held open
    app.run(until=250)
    assert app.safety.active & faults.STALL
    b.pressed = False
    b.jammed = False  # freed (the clutch dropped the spool; the jam was transient)
    b.lines = []
    app.run(until=800)
    assert b.logged("HOME"), b.lines  # it homed again
    assert not b.logged("FAULT LOADCELL_SILENT"), b.lines


def test_timeouts_at_the_schema_minimum_are_not_shorter_than_the_data_they_watch():
    """(were false faults by configuration) The schema accepted emg_timeout_ms = 20 (one
    50 Hz frame spacing; BLE connection intervals of 7.5..50 ms deliver frames in bursts)
    and loadcell_timeout_ms = 20 (two control periods, with the HX711's 12.5 ms conversions
    a read can be 20 ms after the previous one, more with any jitter: with the cost model
    the emulator shows LOADCELL_SILENT about once a second in normal use). Each is a
    configuration that faults in normal wear."""
    c = dict(config.DEFAULTS)
    assert config.merge(dict(c), {"emg_timeout_ms": 20}), "emg_timeout_ms 20 accepted"
    assert config.merge(dict(c), {"loadcell_timeout_ms": 20}), "loadcell_timeout_ms 20 accepted"


def test_release_confirm_longer_than_the_release_is_refused():
    """(was minor) release_confirm_ms could exceed release_ms (2000 > 1000 passes the
    schema): the drive can then never confirm, and every release ends with the clutch."""
    c = dict(config.DEFAULTS)
    assert config.merge(dict(c), {"release_ms": 1000, "release_confirm_ms": 2000})
