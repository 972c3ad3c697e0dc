"""The per-frame path up to the classifier allocates nothing (checked with the heap
locked under MicroPython; under CPython the lock is a no-op and only logic runs)."""
from array import array

import micropython

from core import donning, donning_run, intent, myo
from core.features import FrameTD, RawEnvelope, RawTD
from core.ringbuf import SLOT, PayloadRing


def test_irq_copy_decode_envelope_filter_threshold_with_heap_locked():
    ring = PayloadRing(8)
    slot = bytearray(SLOT)
    s1 = array("l", [0] * 8)
    s2 = array("l", [0] * 8)
    env = RawEnvelope(40)
    filt = intent.MedianFilter(25)
    th = intent.Thresholds(600, 600)
    payload = myo.encode_raw([1, -2, 3, -4, 5, -6, 7, -8], [8, 7, 6, 5, 4, 3, 2, 1])
    frames = 0
    cmd = intent.CLOSE
    micropython.heap_lock()
    try:
        for k in range(200):
            ring.put(k & 3, payload, k)
            n = ring.get(slot)
            if myo.decode_raw(slot, n, s1, s2) == myo.OK:
                if env.push(s1):
                    frames += 1
                    filt.push(k % 1001)
                    cmd = th.decide(filt.median2(), cmd)
                if env.push(s2):
                    frames += 1
                    filt.push((7 * k) % 1001)
                    cmd = th.decide(filt.median2(), cmd)
    finally:
        micropython.heap_unlock()
    assert frames == 91  # 400 samples: first frame after 40, then every 4th
    assert env.frame[0] == 20 * 1 + 20 * 8  # |x| summed over the last 40 samples
    assert env.frame[7] == 20 * 8 + 20 * 1


def test_td_features_donning_map_and_cue_procedure_with_heap_locked():
    ring = PayloadRing(8)
    slot = bytearray(SLOT)
    s1 = array("l", [0] * 8)
    s2 = array("l", [0] * 8)
    td = RawTD(24, 2, 8)
    cmap = donning.ChannelMap(3, [200, 300, 256, 256, 512, 128, 256, 700])
    proc = donning_run.Procedure()
    frames = 0
    payload = myo.encode_raw([1, -2, 3, -4, 5, -6, 7, -8], [-8, 7, -6, 5, -4, 3, -2, 1])
    micropython.heap_lock()
    try:
        for k in range(200):
            ring.put(k & 3, payload, k)
            n = ring.get(slot)
            if myo.decode_raw(slot, n, s1, s2) == myo.OK:
                proc.feed(s1, 5000 * k)
                proc.take_cue()
                if td.push(cmap.apply(s1)):
                    frames += 1
                if td.push(cmap.apply(s2)):
                    frames += 1
    finally:
        micropython.heap_unlock()
    assert frames == (400 - 24) // 4 + 1
    assert td.frame[16] > 0  # every sample crosses zero on every channel


def test_frame_td_with_heap_locked():
    f = FrameTD(10)
    v = array("l", [100, 200, 300, 400, 500, 600, 700, 800])
    n = 0
    micropython.heap_lock()
    try:
        for k in range(100):
            v[k & 7] = 100 + k
            if f.push(v):
                n += 1
    finally:
        micropython.heap_unlock()
    assert n == 91


def test_classifier_intent_and_framing_with_heap_locked():
    """A whole frame past the envelope: the compact forest's permille, the median filter,
    the thresholds and the host-link framing of a telemetry-sized record."""
    from forest_cases import _forest

    from core import forest, frames

    _, path = _forest(seed=17, n=6)
    out = bytearray(frames.MAX_WIRE + 1)
    rec = bytearray(44)
    for fast in (False, True):
        model = forest.load(path, fast)
        it = intent.Intent(intent.Classifier(model, 1), 25, 600, 600)
        x = array("l", [0] * 8)
        n = 0
        micropython.heap_lock()
        try:
            for k in range(120):
                for c in range(8):
                    x[c] = (k * 37 + c * 101) % 801
                it.step(x)
                rec[0] = it.p_open & 0xFF
                n = frames.encode(rec, len(rec), out)
        finally:
            micropython.heap_unlock()
        assert 0 <= it.p_open <= 1000 and it.filter.full() and n > len(rec)
        assert it.p_open == model.permille(x)  # the integer path, not the float one


# The control step (core.app.App.step, with core.safety, core.release, core.homing,
# core.tendon, core.pid and core.telemetry) on the fake board with the heap locked: what
# it does every period in steady state allocates nothing, so a collection never falls
# inside a step. Boot (homing, tare) runs unlocked first; the periods that log an event
# (a fault, arming) may allocate and are run unlocked too. An event tried under the lock
# would not raise (the log swallows MemoryError) but count a lost line: checked.


def _locked_steps(b, app, n, before=None):
    """n control periods, each App.step with the heap locked (under CPython: unlocked),
    the fake world's float physics between them. Returns (min duty, max duty, max x)."""
    from core.ticks import add

    b.record = False  # the fake board keeps no history (its lists would grow)
    lo = hi = 0
    top = 0.0
    for k in range(n):
        if before is not None:
            before(k)
        now = b.ticks_us()
        micropython.heap_lock()
        try:
            app.step(now)
        finally:
            micropython.heap_unlock()
        app.steps += 1
        lo = b.duty if b.duty < lo else lo
        hi = b.duty if b.duty > hi else hi
        top = b.x if b.x > top else top
        b.sleep_until(add(now, app.period))
    assert app.log.lost == 0 and app.log.pending() == 0, app.log._queue
    return lo, hi, top


def test_control_step_button_mode_and_release_with_heap_locked():
    from fakeboard import FakeBoard, cfg, fresh

    from core import faults
    from core.app import App

    b = FakeBoard(fresh("lockbutton"))
    app = App(b, cfg(mode="button"))
    app.run(until=100)  # homing, tare, the load cell clearing: unlocked, logged
    assert app.armed and not app.safety.active, faults.names(app.safety.active)
    frames0 = app.frames

    def press(k):  # 2 s held (retract to the stroke), 2 s released (extend home)
        b.pressed = (k // 200) % 2 == 0

    lo, hi, top = _locked_steps(b, app, 800, press)
    assert hi > 0 and lo < 0 and top > 15.0 and b.x < 0.5 and b.duty == 0
    assert not app.safety.active and app.frames == frames0
    b.pressed = True
    _locked_steps(b, app, 60)
    assert b.x > 5.0
    b.loadcell.value = 0x7FFFFF  # saturated: the safe state, logged in this period
    app.run(until=app.steps + 1)
    app.log.flush()
    assert app.safety.active & faults.LOADCELL_RANGE
    lo, hi, top = _locked_steps(b, app, 100)  # core.release drives the hand free
    assert lo < 0 and hi <= 0 and b.x < 0.5 and b.duty == 0
    assert app.release.state != 0  # DRIVING no more: confirmed or the clutch opened


def test_homing_step_with_heap_locked():
    from fakeboard import cfg

    from core.homing import Homing

    h = Homing(cfg(), 200.0)
    h.begin(5000)
    counts = 5000
    duties = 0
    micropython.heap_lock()
    try:
        for _ in range(300):  # driven out 20 counts per period, then on the end stop
            counts = counts - 20 if counts > 1000 else counts
            duties += h.step(10000, counts)
            if not h.running:
                break
    finally:
        micropython.heap_unlock()
    assert not h.running and not h.late and not h.reversed
    assert h.travel == 4000 and duties < 0


def _threshold_forest(name):
    """One tree: p_open 1 when channel 0 exceeds 500, else 0 (a compact forest file)."""
    from forest_cases import _tmp, _write

    from core import forest

    path = _tmp(name)
    _write(path, [(0, 500, ("leaf", 0), ("leaf", forest.SCALE))], 8)
    return forest.load(path, True)


def test_control_step_emg_mode_with_heap_locked():
    """EMG control from the armband's payloads to the motor: ring, decoding, the raw
    envelope, the compact forest's permille, median filter, thresholds, the target, PID,
    safety, telemetry packed and framed onto the serial port, every period."""
    model = _threshold_forest("lock_emg.bin")
    _emg_locked(model, myo.EMG_RAW, myo.encode_raw([5] * 8, [-5] * 8),
                myo.encode_raw([20] * 8, [-20] * 8), 1)  # 40-sample envelope: 200 or 800
    _emg_locked(model, myo.EMG_FILTERED, myo.encode_filtered([100] * 8),
                myo.encode_filtered([900] * 8), 2)


def _emg_locked(model, mode, rest, effort, every):
    """Notifications (`every` periods: 100/s raw, 50/s filtered) of rest for 1.5 s, then
    of effort (channel 0 above the forest's 500) for 1.5 s, twice, heap locked."""
    from fakeboard import FakeBoard, cfg, fresh

    from core import faults, frames, link, telemetry
    from core.app import MODE_EMG, App

    b = FakeBoard(fresh("lockemg%d" % mode))
    app = App(b, cfg(mode="emg", emg_mode=mode))
    app.intent = intent.Intent(intent.Classifier(model, 1), 25, 600, 600)
    app.mode = MODE_EMG
    b.attach(app)

    def feed(k):
        if k % every == 0:  # the armband: the IRQ handler copies into the ring
            b.handler(k % 4, effort if (k // 150) % 2 == 1 else rest)

    for k in range(100):  # boot and the EMG settling time, then CLOSE arms it
        feed(k)
        app.run(until=app.steps + 1)
    assert app.armed and not app.safety.active, faults.names(app.safety.active)
    frames0 = app.frames
    bytes0 = b.tx_bytes
    lo, hi, top = _locked_steps(b, app, 600, feed)  # rest, open, rest, open
    assert not app.safety.active, faults.names(app.safety.active)
    assert hi > 0 and lo < 0 and top > 15.0, (lo, hi, top)
    assert app.frames - frames0 == 300  # 50 Hz
    assert b.tx_bytes - bytes0 == 300 * b.last_tx_n  # one telemetry frame each
    d = frames.Decoder()
    n = -1
    for i in range(b.last_tx_n):
        n = d.feed(b.last_tx[i])
    assert n > 2 and d.body[1] == link.TELEMETRY
    rec = telemetry.unpack(bytes(d.body[2:n]))
    assert rec[1] == app.frames and rec[4] == intent.OPEN
    assert abs(rec[7] - b.x * 100) <= 31, (rec, b.x)  # 0.01 mm, two periods ago at most
