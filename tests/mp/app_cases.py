"""The application on a fake board: modes, bad input, faults, exceptions."""
import os

from fakeboard import FakeBoard, cfg, fresh

from core import faults, myo
from core.app import MODE_BUTTON, MODE_EMG, App

_cfg = cfg
_fresh = fresh


def _boot(app, board, ms=200):
    """Run ms of control with the load cell answering and tared."""
    app.run(until=app.steps + ms // 10)


def test_no_model_means_button_only_with_fault():
    b = FakeBoard(_fresh("nomodel"))
    app = App(b, _cfg(mode="emg"))
    assert app.mode == MODE_BUTTON
    assert app.info & faults.MODEL
    assert b.logged("MODEL")
    _boot(app, b)
    assert max(b.duties) == 0


def _write_package(root, manifest_text, model_bytes):
    try:
        os.mkdir(root + "/package")
    except OSError:
        pass
    with open(root + "/package/manifest.json", "w") as f:
        f.write(manifest_text)
    if model_bytes is not None:
        with open(root + "/package/model.mpy", "wb") as f:
            f.write(model_bytes)


def test_corrupt_model_refused_never_moves():
    for i, (manifest, blob) in enumerate((
        ("{not json", b"\x4d\x06"),
        ('{"format": 99}', b"\x4d\x06"),
        ('{"format": 1, "features": {"emg_mode": 3}, "files": {"model.mpy": '
         '{"bytes": 4, "sha256": "00"}}, "open_index": 1}', b"junk"),
        ('{"format": 1, "features": {"emg_mode": 1}, "files": {}}', None),
        ('{"format": 1, "features": {"emg_mode": 3}, "files": {"model.mpy": '
         '{"bytes": 4, "sha256": "00"}}, "open_index": 1}', None),
    )):
        b = FakeBoard(_fresh("corrupt%d" % i))
        _write_package(b.ROOT, manifest, blob)
        app = App(b, _cfg(mode="emg"))
        assert app.intent is None, manifest
        assert app.mode == MODE_BUTTON
        assert app.info & faults.MODEL
        assert b.logged("model refused")
        _boot(app, b)
        assert max(b.duties) == 0


def test_button_mode_retracts_while_held_releases_at_once():
    b = FakeBoard(_fresh("button"))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)  # tare, load cell clears
    assert not app.safety.safe(), faults.names(app.safety.active)
    b.pressed = True
    app.run(until=app.steps + 50)
    assert b.duty > 0 and b.x > 1.0
    b.pressed = False
    app.run(until=app.steps + 2)
    assert b.duty < 0
    app.run(until=app.steps + 300)
    assert b.x < 0.5 and b.duty == 0


def test_non_numeric_loadcell_goes_safe_and_logs():
    b = FakeBoard(_fresh("cellnan"))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)
    b.pressed = True
    app.run(until=app.steps + 30)
    assert b.duty > 0
    b.loadcell.value = "nan"
    app.run(until=app.steps + 1)
    assert app.safety.active & faults.LOADCELL_RANGE
    assert b.duty <= 0
    assert b.logged("LOADCELL_RANGE")
    app.run(until=app.steps + 100)
    assert max(b.duties[-100:]) <= 0


def test_exception_in_step_goes_safe_and_loop_survives():
    b = FakeBoard(_fresh("exc"))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)
    b.pressed = True
    app.run(until=app.steps + 30)
    real = b.encoder

    def broken():
        raise OSError(5)

    b.encoder = broken
    app.run(until=app.steps + 5)
    assert b.logged("EXCEPTION")
    assert app.safety.active & faults.EXCEPTION
    assert max(b.duties[-5:]) <= 0
    b.encoder = real
    b.pressed = False  # intent allows: button released
    app.run(until=app.steps + 200)
    assert not app.safety.safe()
    b.pressed = True
    app.run(until=app.steps + 20)
    assert b.duty > 0


def test_bad_payloads_counted_logged_no_motion():
    b = FakeBoard(_fresh("payload"))
    app = App(b, _cfg(mode="button", emg_mode=myo.EMG_RAW))
    b.attach(app)
    _boot(app, b, 500)
    for n in (0, 3, 15, 17, 40):
        b.handler(0, bytes(n))
    app.run(until=app.steps + 1)
    assert app.bad_payloads == 5
    assert app.info & faults.BAD_PAYLOAD
    assert b.logged("BAD_PAYLOAD")
    assert max(b.duties) == 0


def test_emg_mode_without_frames_stays_safe():
    b = FakeBoard(_fresh("emgsilent"))
    app = App(b, _cfg(mode="emg"))
    app.intent = _always_open(app)
    app.mode = MODE_EMG
    _boot(app, b, 1000)
    assert app.safety.active & faults.EMG_TIMEOUT
    assert max(b.duties) == 0


def _always_open(app):
    from core import intent
    return intent.Intent(intent.Classifier(lambda x: [0.0, 1.0], 1), 5, 600, 600)


def _by_value(app):
    """p_open = 1 when channel 0 reads 100, 0 when it reads 0."""
    from core import intent
    return intent.Intent(intent.Classifier(lambda x: [1 - x[0] / 100, x[0] / 100], 1),
                         5, 600, 600)


def _stream(b, t0, t1, value):
    payload = myo.encode_filtered([value] * 8)
    t = t0
    while t < t1:  # frames at 50 Hz
        b.hooks.append((t, lambda: b.handler(0, payload)))
        t += 20000


def test_emg_resumes_only_after_close_intent_then_opens():
    b = FakeBoard(_fresh("emgflow"))
    app = App(b, _cfg(mode="emg", emg_mode=myo.EMG_FILTERED))
    app.intent = _by_value(app)
    app.mode = MODE_EMG
    b.attach(app)
    _stream(b, 0, 1500000, 100)  # the user asks to open before the device is ready
    _stream(b, 1500000, 2000000, 0)
    _stream(b, 2000000, 3000000, 100)
    app.run(until=app.steps + 150)
    assert not app.safety.safe(), faults.names(app.safety.active)
    assert not app.armed and max(b.duties) == 0  # open intent at clearing: stay released
    app.run(until=app.steps + 50)  # close intent: armed
    assert app.armed
    app.run(until=app.steps + 60)  # open intent: retract
    assert b.duty > 0 and b.x > 0.5
    assert len(b.records()) > 100
    app.run(until=app.steps + 50)  # frames stopped at 3 s: timeout within 100 ms
    assert app.safety.active & faults.EMG_TIMEOUT
    assert b.duty <= 0


def test_host_commanded_tendon_and_rearm_only_after_host_releases():
    b = FakeBoard(_fresh("host"))
    app = App(b, _cfg(mode="host"))
    _boot(app, b, 1000)
    app.host_fraction = 0.5
    app.run(until=app.steps + 200)
    assert abs(b.x - 10.0) < 0.3, b.x
    b.loadcell.value = 0x7FFFFF  # saturated conversion: range fault
    app.run(until=app.steps + 1)
    assert b.duty <= 0
    b.loadcell.value = None
    app.run(until=app.steps + 200)
    assert not app.safety.safe() and not app.armed  # host still asks 0.5: wait
    assert b.x < 0.5
    app.host_fraction = 0.0
    app.run(until=app.steps + 2)
    assert app.armed
    app.host_fraction = 0.25
    app.run(until=app.steps + 150)
    assert abs(b.x - 5.0) < 0.3, b.x

