"""The application on a fake board: modes, bad input, faults, exceptions."""
import os

from fakeboard import FakeBoard, cfg, fresh

from core import auth, faults, frames, link, myo, release, service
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


def test_the_flash_is_never_written_with_the_motor_driven():
    """A flash append stalls the ESP32-S3's CPU with the PWM at its duty (a sector erase up
    to 400 ms): the lines wait while the motor is driven; once half the queue waits the
    motor stops first, and drives again at the next step."""
    b = FakeBoard(_fresh("flashdrive"))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)
    duty_at_append = []
    append = b.append

    def watched(path, text):
        duty_at_append.append(b.duty)
        return append(path, text)

    b.append = watched
    b.pressed = True
    app.run(until=app.steps + 20)
    assert b.duty > 0
    written = len(duty_at_append)
    for i in range(5):
        app.log.event("I", "TEST", "while driven %d" % i)
        app.run(until=app.steps + 1)
    assert b.duty > 0 and len(duty_at_append) == written  # they wait
    for i in range(40):
        app.log.event("I", "TEST", "a flood %d" % i)
        app.run(until=app.steps + 1)
    assert len(duty_at_append) > written + 10  # half a queue: written, the motor stopped
    assert b.duty > 0  # and driving again
    b.pressed = False
    app.run(until=app.steps + 300)
    assert app.log.pending() == 0 and b.duty == 0
    assert duty_at_append and all(d == 0 for d in duty_at_append), duty_at_append
    assert app.log.lost == 0


def _watch_collections_and_appends(app, b):
    marks = {"gc": [], "flash": bytearray(1200)}  # flash: a mark per step (little heap)
    append, housekeeping = b.append, app.housekeeping

    def watched_append(path, text):
        marks["flash"][app.steps] = 1
        return append(path, text)

    def watched_housekeeping():
        marks["gc"].append(app.steps)
        return housekeeping()

    b.append = watched_append
    app.housekeeping = watched_housekeeping
    return marks


def test_a_collection_never_shares_a_period_with_a_flash_write():
    """A sector erase is 45 ms and a collection of the heap several: the two in one
    period made the soak's worst collection period 45 ms (limit 30). A due collection
    waits for a period without a flash write, at most GC_EVERY periods."""
    from core.app import GC_EVERY

    b = FakeBoard(_fresh("gcflash"))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)
    b.record = False  # 800 periods of duties: heap this test does not need
    marks = _watch_collections_and_appends(app, b)
    step = app.step
    flood = [False]

    def logging_step(now):
        step(now)
        if flood[0] or (app.steps + 1) % GC_EVERY == 0:  # with the collection due
            app.log.event("I", "TEST", "a line")

    app.step = logging_step
    start = app.steps
    app.run(until=start + 3 * GC_EVERY + 5)
    gc_at = [n for n in marks["gc"] if n > start]
    assert len(gc_at) == 3 and any(marks["flash"][start:]), gc_at
    assert not any(marks["flash"][n] for n in gc_at), gc_at
    flood[0] = True  # every period writes: the collection waits GC_EVERY, no more
    start = app.steps
    app.run(until=start + 5 * GC_EVERY)
    gc_at = [n for n in marks["gc"] if n > start]
    gaps = [b2 - a2 for a2, b2 in zip(gc_at, gc_at[1:])]
    assert len(gc_at) >= 2 and max(gaps) <= 2 * GC_EVERY, gc_at
    _release(app)


def _release(app):
    """core.atomic's hook holds the last App: let this one go (a 192 KiB heap)."""
    from core import atomic

    atomic.before_write = atomic._nothing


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
    app.host_share = 500
    app.renew_lease()  # what every authenticated host command does
    app.run(until=app.steps + 200)
    assert abs(b.x - 10.0) < 0.3, b.x
    b.loadcell.value = 0x7FFFFF  # saturated conversion: range fault
    app.run(until=app.steps + 1)
    assert b.duty <= 0
    b.loadcell.value = None
    app.renew_lease()  # the host keeps asking for 0.5
    app.run(until=app.steps + 200)
    assert not app.safety.safe() and not app.armed  # host still asks 0.5: wait
    assert b.x < 0.5
    app.host_share = 0
    app.renew_lease()
    app.run(until=app.steps + 2)
    assert app.armed
    app.host_share = 250
    app.renew_lease()
    app.run(until=app.steps + 150)
    assert abs(b.x - 5.0) < 0.3, b.x


def test_host_target_lapses_without_a_fresh_message():
    """Host-commanded mode has a lease: a host that goes quiet (crashed, unplugged) does
    not hold the hand open; the target falls to 0 after host_lease_ms."""
    b = FakeBoard(_fresh("lease"))
    app = App(b, _cfg(mode="host", host_lease_ms=1000))
    _boot(app, b, 1000)
    app.host_share = 500
    app.renew_lease()
    app.run(until=app.steps + 90)
    assert b.x > 5.0
    app.run(until=app.steps + 200)  # no message for 2.9 s
    assert b.x < 0.5 and b.duty == 0
    assert b.logged("lease expired")
    app.host_share = 500  # a stale target does not come back by itself
    app.run(until=app.steps + 50)
    assert b.x < 0.5


def test_stuck_button_releases_and_is_ignored_until_let_go():
    b = FakeBoard(_fresh("stuckbtn"))
    app = App(b, _cfg(mode="button", button_max_ms=3000))
    _boot(app, b, 1000)
    b.pressed = True
    app.run(until=app.steps + 150)
    assert b.x > 15.0
    app.run(until=app.steps + 160)  # held 3.1 s
    assert app.safety.active & faults.BUTTON_STUCK
    assert b.duty < 0
    app.run(until=app.steps + 300)
    assert b.x < 0.5 and b.duty == 0  # released although still held
    app.run(until=app.steps + 500)
    assert b.x < 0.5
    b.pressed = False
    app.run(until=app.steps + 100)
    assert not app.safety.safe()
    b.pressed = True
    app.run(until=app.steps + 50)
    assert b.duty > 0


def _jam_and_drop(b, app):
    """Held open, the gear train jams: STALL, the release cannot move the tendon, so the
    clutch is opened; the jam was transient (the spool is free again)."""
    _boot(app, b, 1000)
    b.pressed = True
    app.run(until=app.steps + 50)
    assert b.x > 5.0
    b.jammed = True
    app.run(until=app.steps + 100)
    assert app.safety.active & faults.STALL
    assert app.release.state == release.DROPPED and not b.engaged  # the clutch opened
    b.pressed = False
    b.jammed = False


def test_after_a_clutch_drop_the_device_homes_again_and_actuates_on_the_next_press():
    """An opened clutch leaves the encoder without a reference: the device finds home
    again once the fault clears (clutch engaged), and then works, not safe for ever."""
    b = FakeBoard(_fresh("rehome2"))
    app = App(b, _cfg(mode="button"))
    _jam_and_drop(b, app)
    homed = len(b.logged("HOME"))
    app.run(until=app.steps + 500)
    assert not app.safety.safe(), faults.names(app.safety.active)
    assert len(b.logged("HOME")) > homed and b.engaged  # homed again, spool held
    assert b.x < 0.5
    b.pressed = True  # the next press opens the hand
    app.run(until=app.steps + 50)
    assert b.duty > 0 and b.x > 5.0, (b.duty, b.x)


def _latch_stuck_cell(b, app):
    """Held open, the load cell freezes at a plausible value: LOADCELL_STUCK (latched)."""
    _boot(app, b, 1000)
    b.pressed = True
    app.run(until=app.steps + 50)
    assert b.x > 5.0 and b.engaged
    b.loadcell.value = b.loadcell.base()
    app.run(until=app.steps + 20)
    assert app.safety.active & faults.LOADCELL_STUCK


def test_a_latched_fault_leaves_the_clutch_open_and_never_homes_again():
    """A latched fault (a sensor that cannot be trusted any more) ends, once the drive
    confirmed the release, with the clutch open for good: no re-homing engages it, no
    press moves the tendon, until a restart after repair."""
    b = FakeBoard(_fresh("latched"))
    app = App(b, _cfg(mode="button"))
    _latch_stuck_cell(b, app)
    homed = len(b.logged("HOME"))
    b.pressed = False
    app.run(until=app.steps + 100)
    # confirmed by the encoder alone (the cell is not asked): released, not dropped ...
    assert app.release.state == release.RELEASED and b.x < 0.5
    assert not b.engaged  # ... and yet the clutch is opened
    n = len(b.duties)
    for _ in range(3):  # the user tries again, and again
        app.run(until=app.steps + 200)
        b.pressed = not b.pressed
        assert not b.engaged, "clutch engaged again while latched"
    assert app.safety.active & faults.LOADCELL_STUCK
    assert len(b.logged("HOME")) == homed  # never homed again
    assert max(b.duties[n:]) == 0 and min(b.duties[n:]) == 0  # never driven



def test_a_latched_fault_during_a_re_homing_ends_it_with_the_clutch_open():
    """The homing after a clutch drop is no exception: a latched fault raised while it
    runs stops it (nothing is zeroed on a device that cannot be trusted) and the clutch
    is opened again once the release ran."""
    b = FakeBoard(_fresh("latchhome"))
    app = App(b, _cfg(mode="button"))
    _jam_and_drop(b, app)
    homed = len(b.logged("HOME"))
    n = 0
    while not app.homing.running and n < 1000:  # the fault clears: the re-homing starts
        app.run(until=app.steps + 1)
        n += 1
    assert app.homing.running and b.engaged
    b.loadcell.value = b.loadcell.base()  # the cell freezes: LOADCELL_STUCK
    app.run(until=app.steps + 20)
    assert app.safety.active & faults.LOADCELL_STUCK
    app.run(until=app.steps + 200)
    assert len(b.logged("HOME")) == homed, b.logged("HOME")  # not finished, not zeroed
    assert not b.engaged and b.x < 0.5
    b.pressed = True
    app.run(until=app.steps + 100)
    assert not b.engaged and max(b.duties[-100:]) <= 0


_KEY = bytes(range(32))


def _wire(body):
    out = bytearray(frames.MAX_WIRE + 1)
    return bytes(out[:frames.encode(body, len(body), out)])


def _replies(b, typ):
    """(code, reason) of the ACK/NAK frames the device wrote for message type typ."""
    d = frames.Decoder()
    got = []
    for chunk in b.tx:
        for byte in chunk:
            n = d.feed(byte)
            if n >= 4 and d.body[1] in (link.ACK, link.NAK) and d.body[2] == typ:
                got.append((d.body[1], d.body[3]))
    return got


def _host_holding(name):
    """Host mode, a provisioned device, the host holding the tendon at half the stroke
    through a signed TENDON message on the USB port (lease 1 s)."""
    b = FakeBoard(_fresh(name))
    app = App(b, _cfg(mode="host", host_lease_ms=1000))
    a = app.auth
    a.provision(_KEY)
    _boot(app, b, 1000)
    b.rx += _wire(link.body(link.TENDON, link.sign(a.hmac, a.nonce, link.TENDON, 1,
                                                   b"\xf4\x01")))  # 500 permille
    app.run(until=app.steps + 60)
    assert b.x > 5.0, b.x
    return b, app


def _every(b, t0, t1, every, make):
    t, i = t0, 0
    while t < t1:
        i += 1
        b.hooks.append((t, lambda i=i: setattr(b, "rx", b.rx + make(i))))
        t += every


def test_keepalive_renews_the_host_lease_through_the_link():
    """KEEPALIVE, signed and fresh, is what keeps a host's target standing between
    commands: with one every 200 ms the tendon stays held for 3 s (three leases); when
    they stop, the target lapses within the lease."""
    b, app = _host_holding("keepalive")
    a = app.auth
    _every(b, b.t, b.t + 3000000, 200000, lambda i: _wire(link.body(
        link.KEEPALIVE, link.sign(a.hmac, a.nonce, link.KEEPALIVE, 1 + i, b""))))
    app.run(until=app.steps + 300)
    assert b.x > 5.0 and not b.logged("lease expired"), b.x
    assert _replies(b, link.KEEPALIVE).count((link.ACK, 0)) >= 14
    app.run(until=app.steps + 250)  # no keepalive for 2.7 s
    assert b.logged("lease expired") and b.x < 0.5, b.x


def test_an_unauthenticated_keepalive_is_refused_and_renews_nothing():
    """A KEEPALIVE without the key (a forged MAC, or none) is refused at the link and
    never reaches the lease: the host's target lapses as if nothing came."""
    b, app = _host_holding("forgedka")
    a = app.auth
    wrong = auth.Hmac(bytes(32))
    rejected = a.rejected

    def forged(i):
        if i % 3 == 0:  # bare: no counter, no MAC
            return _wire(link.body(link.KEEPALIVE))
        if i % 3 == 1:  # a counter and a MAC of zeros
            return _wire(link.body(link.KEEPALIVE, bytes(20)))
        return _wire(link.body(link.KEEPALIVE, link.sign(wrong, a.nonce, link.KEEPALIVE,
                                                         1 + i, b"")))  # another key

    _every(b, b.t, b.t + 3000000, 200000, forged)
    app.run(until=app.steps + 300)
    assert b.logged("lease expired") and b.x < 0.5, b.x
    naks = _replies(b, link.KEEPALIVE)
    assert len(naks) >= 14, naks
    assert set(naks) == {(link.NAK, link.R_MALFORMED), (link.NAK, link.R_UNAUTH)}, naks
    assert a.rejected - rejected == len(naks)


def _watch_files(b):
    """(file, duty) at each file core.atomic replaces on flash, from its open for writing."""
    from core import atomic

    seen = []

    def watched(path, mode="r"):
        if "w" in mode:
            seen.append((path.split("/")[-1], b.duty))
        return open(path, mode)

    atomic.open = watched
    return seen


def _unwatch_files():
    from core import atomic

    del atomic.open


def _driving(name):
    b = FakeBoard(_fresh(name))
    app = App(b, _cfg(mode="button"))
    _boot(app, b, 1000)
    b.record = False
    b.pressed = True
    app.run(until=app.steps + 20)
    assert b.duty > 0
    return b, app


def test_a_config_set_while_driven_stops_the_motor_before_the_flash_write():
    """REVIEW helper-24: the host's CONFIG_SET (and the Myo's address, a calibration or a
    donning finishing, a key provisioned) replaced config.json from inside the step with
    the PWM at the last period's duty; core.atomic now stops the motor first."""
    import json

    b, app = _driving("cfgdriven")
    seen = _watch_files(b)
    try:
        body = json.dumps({"l_open": 600}).encode()
        service.handle(app, app.usb, link.CONFIG_SET, body, 0, len(body))
        app._remember_myo(b"\x01\x02\x03\x04\x05\x06")  # what myo.poll calls, in the step
    finally:
        _unwatch_files()
    assert seen and all(d == 0 for _, d in seen), seen
    app.run(until=app.steps + 5)
    assert b.duty > 0  # and it drives again
    _release(app)
