"""Boot-time stroke calibration (core.calibrate) on its own and in the app, on a fake
board whose load cell reads a hand that stiffens as the tendon retracts."""
import json

import micropython
from fakeboard import FakeBoard, cfg, fresh

from core import calibrate, faults, intent
from core.app import MODE_EMG, App
from core.config import DEFAULTS

_cfg = cfg
_fresh = fresh


def _hand(b, n_per_mm, slack_mm=0.0):
    """The load cell reads n_per_mm for every mm of retraction past slack_mm (plus the
    fake cell's noise: identical conversions would be a stuck ADC)."""
    cell = b.loadcell
    cell.n_per_mm = 0.0  # this hand replaces the fake board's own
    noisy = cell.read

    def read():
        if cell.value is not None:
            return noisy()
        d = b.x - slack_mm
        cell.force = n_per_mm * d if d > 0.0 else 0.0
        return noisy()

    cell.read = read


def _saved(root):
    try:
        with open(root + "/config.json") as f:
            return json.load(f)
    except OSError:
        return {}


def _stroke_logged(b):
    lines = b.logged("CALIBRATE stroke=")
    assert len(lines) == 1, b.lines
    return float(lines[0].split("stroke=")[1].split()[0])


def _boot(name, n_per_mm=3.0, **kw):
    b = FakeBoard(_fresh(name))
    _hand(b, n_per_mm)
    app = App(b, _cfg(mode=kw.pop("mode", "button"), calibrate_at_boot=True, **kw))
    return b, app


def test_step_allocates_nothing_while_waiting_and_pulling():
    cal = calibrate.Calibration(_cfg())
    xs = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0]
    fs = [0.0, 1.0, 2.0, 5.0, 10.0, 20.0]
    duty = 0
    total = 0
    micropython.heap_lock()
    try:
        for k in range(50):  # load cell not tared yet
            duty = cal.step(k * 10000, 0.0, 0.0, False, True, False, 1000)
            total += duty
        for k in range(300):
            i = k % 6
            duty = cal.step(500000 + k * 10000, xs[i], fs[i], True, False, False, 1000)
            total += duty
    finally:
        micropython.heap_unlock()
    assert cal.state == calibrate.PULL and cal.running()
    assert duty == DEFAULTS["calib_duty"] and total == 300 * DEFAULTS["calib_duty"]
    assert cal.step(4000000, 9.0, 0.0, True, False, False, 0) == 0  # safety: no retraction
    assert cal.step(4010000, 11.8, 30.0, True, False, False, 1000) == 0
    assert cal.state == calibrate.DONE and cal.stroke == 10.8
    assert cal.step(4020000, 11.8, 30.0, True, False, False, 1000) == 0  # stays done


def test_calibrates_saves_then_releases_home_and_uses_the_new_stroke():
    b, app = _boot("ok", n_per_mm=3.0)  # 30 N at 10 mm: stroke 9 mm
    app.run(until=50)
    assert app.calib is not None and max(b.duties) == 0  # tare, load cell clearing: still
    app.run(until=400)
    assert app.calib is None
    stroke = _stroke_logged(b)
    assert 8.8 <= stroke <= 9.2, stroke
    assert max(b.duties) == DEFAULTS["calib_duty"]  # slow pull, never more
    saved = _saved(b.ROOT)
    assert saved["stroke_mm"] == stroke and saved["calibrate_at_boot"] is False
    assert app.cfg["stroke_mm"] == stroke and app.tendon.stroke == stroke
    assert b.x < 0.5 and b.duty == 0  # released home, motor off
    tare = [i for i, ln in enumerate(b.lines) if " TARE " in ln]
    clear = [i for i, ln in enumerate(b.lines) if "CLEAR LOADCELL_SILENT" in ln]
    done = [i for i, ln in enumerate(b.lines) if "CALIBRATE stroke=" in ln]
    assert tare and clear and tare[0] < clear[0] < done[0]
    b.pressed = True  # button mode: the hand now opens to the calibrated stroke
    app.run(until=app.steps + 300)
    assert abs(b.x - stroke) < 0.3, b.x


def test_stiffer_hand_gives_shorter_stroke():
    strokes = []
    for name, k in (("softhand", 2.0), ("stiffhand", 4.0)):
        b, app = _boot(name, n_per_mm=k)
        app.run(until=500)
        strokes.append(_stroke_logged(b))
    assert abs(strokes[0] - 14.0) <= 0.2 and abs(strokes[1] - 6.5) <= 0.2, strokes


def test_button_aborts_keeps_stroke_and_releases():
    b, app = _boot("button")
    app.run(until=120)
    assert b.duty == DEFAULTS["calib_duty"] and b.x > 1.0  # pulling
    b.pressed = True
    app.run(until=app.steps + 3)
    aborted = b.logged("aborted: button pressed")
    assert aborted and "stroke stays 20.0 mm" in aborted[0], b.lines
    assert app.calib is None and app.tendon.stroke == 20.0
    assert app.cfg["calibrate_at_boot"] is True  # still asked for: next boot tries again
    assert "stroke_mm" not in _saved(b.ROOT)
    app.run(until=app.steps + 200)  # still held: not armed, so home and off
    assert max(b.duties[-200:]) <= 0 and b.x < 0.5


def test_fault_aborts_and_the_safe_state_releases():
    b, app = _boot("fault")
    app.run(until=120)
    assert b.duty > 0
    b.loadcell.value = "nan"
    app.run(until=app.steps + 2)
    assert app.safety.active & faults.LOADCELL_RANGE
    assert b.logged("aborted: fault LOADCELL_RANGE"), b.lines
    assert max(b.duties[-2:]) <= 0
    app.run(until=app.steps + 300)
    assert b.x < 0.5 and app.tendon.stroke == 20.0 and "stroke_mm" not in _saved(b.ROOT)


def test_no_resistance_at_travel_limit_aborts():
    b, app = _boot("slack", n_per_mm=0.0)  # tendon detached: force never rises
    app.run(until=600)
    assert b.logged("aborted: no resistance at the travel limit"), b.lines
    assert max(b.duties) == DEFAULTS["calib_duty"]
    assert app.tendon.stroke == 20.0 and b.x < 0.5


def test_implausibly_short_stroke_aborts():
    b = FakeBoard(_fresh("short"))
    _hand(b, 40.0, slack_mm=1.0)  # 30 N at 1.75 mm: less than MIN_STROKE_MM
    app = App(b, _cfg(mode="button", calibrate_at_boot=True))
    app.run(until=300)
    assert b.logged("aborted: stroke too short"), b.lines
    assert app.tendon.stroke == 20.0


def test_soft_force_limit_caps_the_target_force():
    b, app = _boot("softlimit", n_per_mm=6.0, calib_force_n=90.0, force_soft_n=40.0)
    app.run(until=400)
    stroke = _stroke_logged(b)  # stopped at 40 N (6.7 mm), not 90 N
    assert 5.5 <= stroke <= 5.9, stroke


def test_load_cell_never_ready_gives_up_without_moving():
    b, app = _boot("silent")
    b.loadcell.silent = True
    app.run(until=700)
    assert b.logged("aborted: load cell not ready"), b.lines
    assert max(b.duties) == 0 and app.tendon.stroke == 20.0


def test_emg_mode_waits_for_calibration_then_for_close():
    b, app = _boot("emg", mode="emg")
    app.intent = intent.Intent(intent.Classifier(lambda x: [0.0, 1.0], 1), 5, 600, 600)
    app.mode = MODE_EMG
    b.attach(app)  # link up, no frames: EMG would time out if it were needed
    app.run(until=400)
    assert app.calib is None and _stroke_logged(b) > 5.0
    assert max(b.duties) == DEFAULTS["calib_duty"]
    app.run(until=app.steps + 200)  # no frames now EMG drives: safe state, stays home
    order = [ln.split()[2] for ln in b.lines if "CALIBRATE stroke=" in ln or "EMG_TIMEOUT" in ln]
    assert order == ["CALIBRATE", "FAULT"], b.lines  # EMG was not needed while calibrating
    assert app.safety.active & faults.EMG_TIMEOUT
    assert max(b.duties[-200:]) <= 0 and b.x < 0.5


def test_not_asked_or_no_orthosis_means_no_calibration():
    for name, kw in (("off", {}), ("noact", {"calibrate_at_boot": True, "actuate": False})):
        b = FakeBoard(_fresh(name))
        _hand(b, 3.0)
        app = App(b, _cfg(mode="button", **kw))
        assert app.calib is None
        app.run(until=200)
        assert not b.logged("CALIBRATE") and max(b.duties) == 0
