"""Single-fault rules below the HIL matrix, under CPython and MicroPython: the config
schema, atomic writes, the release's two channels, homing's encoder test, the clock, the
order of act and report, bounded work per step, best-effort notifications."""
import json
import os

from fakeboard import FakeBoard, cfg, fresh, raises

from core import atomic, config, faults, link, release
from core.app import App
from core.clock import AGE_MAX, Clock, age
from core.homing import Homing


def _root(name):
    return fresh(name)


def _write(root, data):
    with open(root + "/config.json", "w") as f:
        f.write(data if isinstance(data, str) else json.dumps(data))


def test_schema_refuses_out_of_range_and_unknown_values():
    c = dict(config.DEFAULTS)
    for bad in ({"force_hard_n": 500.0}, {"release_ms": 0}, {"control_hz": 0},
                {"stroke_mm": -3.0}, {"kp": float("nan")}, {"mode": "turbo"},
                {"emg_mode": 2}, {"myo_address": "xyz"}, {"force_soft_n": 76.0},
                {"watchdog_ms": 100}, {"nonsense": 1}, {"l_open": "600"}):
        err = config.merge(c, bad)
        assert err, bad
    assert c == config.DEFAULTS  # nothing applied
    assert config.merge(c, {"force_hard_n": 70, "force_soft_n": 55.0}) is None
    assert c["force_hard_n"] == 70.0 and type(c["force_hard_n"]) is float


def test_schema_cross_checks_refuse_what_each_range_allows():
    """Each value within its own range, the pair not: the check between keys is what
    refuses (a soft limit at or above the hard one never stops a retraction before the
    fault; a watchdog shorter than 20 periods resets a healthy loop; timeouts shorter than
    the data they watch fault in normal wear)."""
    from core import schema

    c = dict(config.DEFAULTS)
    for bad, why in (
        ({"force_soft_n": 50.0, "force_hard_n": 40.0}, "force_soft_n must be below force_hard_n"),
        ({"force_soft_n": 45.0, "force_hard_n": 45.0}, "force_soft_n must be below force_hard_n"),
        ({"control_hz": 50, "watchdog_ms": 300}, "watchdog_ms must span at least 20 control "
         "periods"),
        ({"control_hz": 50, "loadcell_timeout_ms": 50}, "loadcell_timeout_ms must be at least "
         "two control periods and 15 ms"),
        ({"control_hz": 50, "emg_timeout_ms": 85}, "emg_timeout_ms must be at least 70 ms and a "
         "control period"),
        ({"release_ms": 1000, "release_confirm_ms": 1000}, "release_confirm_ms must be shorter "
         "than release_ms"),
    ):
        for k in bad:
            assert schema._check(k, bad[k])[1] is None, (k, bad[k])  # in range alone
        assert config.merge(dict(c), bad) == why, bad
    for good in ({"force_soft_n": 39.5, "force_hard_n": 40.0},
                 {"control_hz": 50, "watchdog_ms": 400, "loadcell_timeout_ms": 55,
                  "emg_timeout_ms": 90},
                 {"release_ms": 1000, "release_confirm_ms": 950}):
        assert config.merge(dict(c), good) is None, good  # at each limit: allowed


def test_missing_unreadable_or_uncalibrated_config_is_an_error_not_defaults():
    root = _root("cfgload")
    try:
        os.remove(root + "/config.json")
    except OSError:
        pass
    assert config.load(root)[1]  # missing
    _write(root, '{"stroke_mm": 2')
    assert "unreadable" in config.load(root)[1]
    _write(root, {"stroke_mm": 12.0})
    assert "loadcell_counts_per_n" in config.load(root)[1]  # never the nominal scale
    _write(root, {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0, "release_ms": 0})
    assert "release_ms" in config.load(root)[1]
    _write(root, {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0, "future_key": 1})
    cfg_, err = config.load(root)
    assert err is None and cfg_["stroke_mm"] == 12.0  # an unknown key alone is no reason


def test_a_device_with_a_bad_config_never_actuates():
    root = _root("cfgbad")
    _write(root, {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0,
                  "force_hard_n": 500.0, "mode": "button"})
    b = FakeBoard(root)
    app = App(b)
    assert app.safety.active & faults.CONFIG
    app.run(until=100)
    b.pressed = True
    app.run(until=400)
    assert max(b.duties) == 0 and not b.engaged  # never driven, clutch left open
    assert b.logged("no actuation until the clinic")


def test_config_save_is_atomic_and_checked():
    root = _root("cfgsave")
    _write(root, {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0})
    try:
        config.save(root, {"force_hard_n": 500.0})
        raise AssertionError("saved an out-of-range value")
    except ValueError:
        pass
    with open(root + "/config.json") as f:
        assert json.load(f) == {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0}
    config.save(root, {"stroke_mm": 13.5})
    with open(root + "/config.json") as f:
        assert json.load(f)["stroke_mm"] == 13.5
    assert "config.json.new" not in os.listdir(root)


def test_atomic_write_keeps_the_old_file_when_the_new_one_fails():
    root = _root("atomic")
    path = root + "/secret.bin"
    atomic.write(path, b"old-key")

    class Full:
        def write(self, data):
            return len(data) // 2  # a flash that took half

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    real_open = atomic.open if hasattr(atomic, "open") else None
    atomic.open = lambda p, mode="r": Full() if "w" in mode else _builtin_open(p, mode)
    try:
        try:
            atomic.write(path, b"new-key-that-does-not-fit")
            raise AssertionError("a short write was accepted")
        except OSError:
            pass
    finally:
        if real_open is None:
            del atomic.open
        else:
            atomic.open = real_open
    with open(path, "rb") as f:
        assert f.read() == b"old-key"


def _builtin_open(p, mode):
    return open(p, mode)


def test_provision_failing_to_write_keeps_the_old_key():
    root = _root("prov")
    a = link.Auth(root)
    a.provision(bytes(range(32)))
    old = a.hmac
    real = atomic.write

    def fail(path, data):
        raise OSError(28)

    atomic.write = fail
    try:
        try:
            a.provision(bytes(32))
            raise AssertionError("provisioned without writing the secret")
        except OSError:
            pass
    finally:
        atomic.write = real
    assert a.hmac is old  # the host that knows the old key is not locked out


_CPM = 200.0  # encoder counts per mm (the fake board's)


def _rel(r, x_mm, encoder_ok, force_n, force_ok, c=config.DEFAULTS):
    """Release.step in the units it works in: encoder and load-cell counts."""
    return r.step(10000, int(x_mm * _CPM), encoder_ok,
                  int(force_n * c["loadcell_counts_per_n"]), force_ok)


def test_release_confirms_with_both_sensors_and_falls_back_to_the_clutch():
    c = dict(config.DEFAULTS)
    r = release.Release(c, _CPM)
    # home by the encoder but the force still high: keep driving
    for _ in range(10):
        assert _rel(r, 0.1, True, 20.0, True) < 0
    # both agree: confirmed after release_confirm_ms, then motor off
    for _ in range(c["release_confirm_ms"] // 10):
        d = _rel(r, 0.1, True, 1.0, True)
    assert r.state == release.RELEASED and d == 0
    # the encoder says home, no load cell: the encoder alone confirms
    r.restart()
    for _ in range(c["release_confirm_ms"] // 10 + 1):
        _rel(r, 0.0, True, 0.0, False)
    assert r.state == release.RELEASED
    # neither sensor trusted: drive the whole release_ms, then the clutch
    r.restart()
    n = 0
    while r.state == release.DRIVING:
        assert _rel(r, 5.0, False, 50.0, False) <= 0
        n += 1
    assert r.state == release.DROPPED and n == c["release_ms"] // 10
    # never a retraction, whatever the sensors say
    r.restart()
    for x in (-5.0, 0.0, 30.0):
        assert _rel(r, x, True, -3.0, True) <= 0


def test_homing_catches_a_reversed_encoder():
    h = Homing(dict(config.DEFAULTS), 200.0)
    h.begin(0)
    counts = 0
    while h.running:
        duty = h.step(10000, counts)
        counts -= duty // 4  # driven outwards, the count grows: wired backwards
    assert h.reversed
    h.begin(1000)
    counts = 1000
    while h.running:
        duty = h.step(10000, counts)
        if counts > 0:
            counts += duty // 4
    assert not h.reversed and not h.late and h.travel == 1000


def test_homing_without_an_end_stop_ends_at_its_timeout():
    """The count keeps moving outwards (no end stop where one should be): homing stops
    driving after home_timeout_ms instead of pushing the motor for ever."""
    c = dict(config.DEFAULTS)
    h = Homing(c, 200.0)
    h.begin(0)
    counts = n = 0
    duty = None
    while h.running and n < 2 * c["home_timeout_ms"] // 10:
        duty = h.step(10000, counts)
        assert duty <= 0  # homing never retracts
        counts += duty // 40  # 10 counts a period outwards, never still
        n += 1
    assert not h.running and h.late and not h.reversed
    assert n == c["home_timeout_ms"] // 10 and duty == 0


class _NoEndStop(FakeBoard):
    """The spool turns on past where the end stop should be: driven outwards, the count
    keeps falling (the tendon off its stop, a slipping coupling)."""

    def __init__(self, root):
        FakeBoard.__init__(self, root)
        self.unwound = 0  # counts paid out beyond the fake board's own end stop

    def sleep_until(self, t):
        t0 = self.t
        FakeBoard.sleep_until(self, t)
        if self.duty < 0 and self.engaged:
            self.unwound += -self.duty * (self.t - t0) * 3 // 1000000  # 15 mm/s at full

    def encoder(self):
        return FakeBoard.encoder(self) - self.unwound


def test_boot_homing_without_an_end_stop_times_out_with_the_motor_off():
    c = cfg(mode="button")
    b = _NoEndStop(_root("noendstop"))
    app = App(b, c)
    limit = c["home_timeout_ms"] // 10
    app.run(until=limit + 50)
    assert not app.homing.running and app.homing.late
    assert b.logged("no end stop within %d ms" % c["home_timeout_ms"])
    driven = [d for d in b.duties if d != 0]
    assert driven and max(driven) == -c["home_duty"] and min(driven) == -c["home_duty"]
    assert len(driven) <= limit + 1  # driven outwards for home_timeout_ms, then off
    assert b.duties[-1] == 0 and max(b.duties[-50:]) == 0


class _ReversedEncoder(FakeBoard):
    """Encoder channels swapped: the count grows as the tendon extends."""

    def encoder(self):
        return -FakeBoard.encoder(self)


def test_a_boot_homing_that_finds_the_encoder_reversed_latches_encoder():
    """Power back with the tendon out (10 mm) and the encoder wired backwards: the boot
    homing sees the count grow while it extends; the app latches ENCODER there, before
    any press, and no press retracts after it."""
    b = _ReversedEncoder(_root("homerev"))
    b.x = 10.0
    app = App(b, cfg(mode="button"))
    n = 0
    while (app.homing.running or app._home_pending or not app.steps) and n < 1000:
        app.run(until=app.steps + 1)
        n += 1
    assert not app.homing.running and app.homing.reversed
    assert app.safety.active & faults.ENCODER, faults.names(app.safety.active)
    assert b.logged("reversed")
    assert max(b.duties) <= 0
    app.run(until=app.steps + 400)  # the release runs (its drive, then the clutch)
    b.pressed = True
    app.run(until=app.steps + 200)
    assert app.safety.active & faults.ENCODER
    assert max(b.duties) <= 0 and not b.engaged and b.x < 0.5


def test_clock_and_ages_never_wrap():
    c = Clock(0x3FFFFF00)
    c.s = c.us = 0  # count from here
    t = 0x3FFFFF00
    for _ in range(300):  # across the 2**30 tick wrap, a little over 3 s in 10 ms steps
        t = (t + 10000) & 0x3FFFFFFF
        assert c.update(t) == 10000
    assert (c.s, c.us) == (3, 0)
    a = 0
    for _ in range(10000):
        a = age(a, 100000)
    assert a == AGE_MAX


class _Trace(FakeBoard):
    """Records the order of the board calls."""

    def __init__(self, root):
        FakeBoard.__init__(self, root)
        self.calls = []

    def motor(self, duty):
        self.calls.append("motor")
        FakeBoard.motor(self, duty)

    def console(self, line):
        self.calls.append("log")
        FakeBoard.console(self, line)

    def serial_write(self, data):
        self.calls.append("usb")
        return FakeBoard.serial_write(self, data)


def test_a_fault_commands_the_motor_before_it_logs():
    b = _Trace(_root("order"))
    app = App(b, cfg(mode="button"))
    app.run(until=100)
    b.pressed = True
    app.run(until=130)
    b.loadcell.value = 0x7FFFFF  # the next conversion: a range fault
    b.calls = []
    app.run(until=131)
    assert app.safety.active & faults.LOADCELL_RANGE
    assert "motor" in b.calls and "log" in b.calls
    assert b.calls.index("motor") < b.calls.index("log")
    assert b.duty < 0


def test_exception_in_the_fault_path_still_releases():
    b = FakeBoard(_root("failfail"))
    app = App(b, cfg(mode="button"))
    app.run(until=100)
    b.pressed = True
    app.run(until=150)
    assert b.x > 5.0

    def broken():
        raise OSError(5)

    def no_memory(line):
        raise MemoryError("memory allocation failed")

    b.encoder = broken
    b.console = no_memory
    app.run(until=150 + 400)
    assert b.duty == 0 and b.x < 0.5  # released open loop, bounded, motor off
    assert app.safety.active & faults.EXCEPTION


def test_fail_falls_back_to_motor_off_and_clutch_open_when_the_release_raises():
    """The step raises, and the release fail() commands raises too (out of memory in
    it): the fallback is motor off and the clutch open, so the non-backdriving gearbox
    cannot hold the hand where the failing step left it."""
    b = FakeBoard(_root("failrel"))
    app = App(b, cfg(mode="button"))
    app.run(until=100)
    b.pressed = True
    app.run(until=150)
    assert b.x > 5.0 and b.duty > 0 and b.engaged

    def broken():
        raise OSError(5)

    def no_memory(*args):
        raise MemoryError("memory allocation failed")

    b.encoder = broken
    app.release.step = no_memory
    app.run(until=151)
    assert b.duty == 0 and not b.engaged, (b.duty, b.engaged)
    assert app.safety.active & faults.EXCEPTION and b.logged("EXCEPTION")
    app.run(until=200)
    assert max(b.duties[-50:]) == 0 and min(b.duties[-50:]) == 0
    assert not b.engaged and b.x < 0.5  # the free spool let the hand close


def test_a_loop_that_ends_by_an_exception_leaves_the_motor_off_and_the_clutch_open():
    """Ctrl-C in the middle of a step (not an Exception: fail() does not catch it), or the
    scheduler's own board call raising: App.run ends, and on its way out frees the hand."""
    def interrupt():
        raise KeyboardInterrupt

    def dead_timer(t):
        raise OSError(5)

    for name, part, fn, exc in (("loopkbd", "encoder", interrupt, KeyboardInterrupt),
                                ("looptimer", "sleep_until", dead_timer, OSError)):
        b = FakeBoard(_root(name))
        app = App(b, cfg(mode="button"))
        app.run(until=100)
        b.pressed = True
        app.run(until=150)
        assert b.duty > 0 and b.engaged
        setattr(b, part, fn)
        assert raises(exc, app.run, 200)
        assert b.duty == 0 and not b.engaged, (name, b.duty, b.engaged)
        assert b.logged(" STOP ")


def test_a_flooded_usb_port_costs_a_step_only_its_budget():
    from core import app as app_module

    n = 8 * 1024  # a host that wrote 8 KiB of garbage at once
    garbage = bytes(n)  # before the app: one block a fragmented 192 KiB heap may not hold
    b = FakeBoard(_root("flood"))
    app = App(b, cfg(mode="button"))
    app.run(until=10)
    b.rx = garbage
    app.run(until=11)
    assert len(b.rx) == n - app_module.RX_BUDGET
    app.run(until=20)
    assert len(b.rx) == n - 10 * app_module.RX_BUDGET


def test_a_failed_notify_is_counted_never_raised():
    from fakeboard import FakeBle, FakeBt

    from drivers.ble_link import BleLink

    class Ble(FakeBle):
        def gatts_notify(self, conn, handle, data):
            if self.n >= 40:
                raise OSError(12)  # ENOMEM: out of mbufs
            FakeBle.gatts_notify(self, conn, handle, data)

    ble = Ble()
    server = BleLink(FakeBt(), ble, "x", lambda code, text: None)
    server.conn = 1
    server.secure = True
    assert server.write(bytes(60)) == 0  # three chunks: the third fails
    assert server.notify_failed == 1
    assert server.write(bytes(10)) == 0
    assert server.notify_failed == 2


def test_usb_output_ring_drops_whole_messages_never_blocks():
    from drivers.usbtx import TxRing

    r = TxRing(64)
    assert r.put(bytes(range(40))) == 40
    assert r.put(bytes(30)) == 0 and r.dropped == 1  # would not fit: dropped whole
    out = bytearray(64)
    assert r.take(out, 25) == 25 and out[:25] == bytes(range(25))
    assert r.put(bytes([7]) * 40) == 40  # wraps the end of the ring
    a, b = r.chunks(100)
    got = bytes(a) + bytes(b)
    assert got == bytes(range(25, 40)) + bytes([7]) * 40
    r.drop(len(got))
    assert r.used() == 0


class _Link:
    name = "usb"

    def __init__(self):
        self.sent = []

    def ack(self, typ):
        self.sent.append(("ack", typ))

    def nak(self, typ, reason):
        self.sent.append(("nak", typ, reason))

    def send(self, typ, payload):
        self.sent.append(("send", typ))


def test_config_set_out_of_range_is_refused_on_the_device():
    from core import service

    root = _root("cfgset")
    _write(root, {"stroke_mm": 12.0, "loadcell_counts_per_n": 20000.0})
    b = FakeBoard(root)
    app = App(b, cfg(mode="button"))
    ln = _Link()
    for bad in ({"force_hard_n": 500.0}, {"release_ms": 0}, {"control_hz": 0}):
        body = json.dumps(bad).encode()
        service.handle(app, ln, link.CONFIG_SET, body, 0, len(body))
        assert ln.sent[-1] == ("nak", link.CONFIG_SET, link.R_RANGE), bad
    assert app.cfg["force_hard_n"] == 75.0 and app.cfg["release_ms"] == 3000
    with open(root + "/config.json") as f:
        assert "force_hard_n" not in json.load(f)
    app.log.flush()
    assert b.logged("refused over usb: force_hard_n")
    body = json.dumps({"l_open": 650}).encode()
    service.handle(app, ln, link.CONFIG_SET, body, 0, len(body))
    assert ln.sent[-1] == ("ack", link.CONFIG_SET) and app.cfg["l_open"] == 650


def test_a_release_that_tightens_the_tendon_opens_the_clutch_early():
    """An extending drive under which the tension climbs: the motor is not obeying (a
    stuck H-bridge switch); waiting out release_ms would hold the hand open 3 s longer."""
    c = dict(config.DEFAULTS)
    r = release.Release(c, _CPM)
    f = 20.0
    n = 0
    while r.state == release.DRIVING and n < 1000:
        f += 0.5
        _rel(r, 10.0, False, f, True)
        n += 1
    assert r.state == release.DROPPED and n <= 31


def test_a_release_that_cannot_move_opens_the_clutch_early():
    """An extending drive under which the encoder does not move, away from home: a jammed
    gear train; the clutch frees the spool instead of pushing for release_ms."""
    c = dict(config.DEFAULTS)
    r = release.Release(c, _CPM)
    n = 0
    while r.state == release.DRIVING and n < 1000:
        _rel(r, 12.0, True, 30.0, True)
        n += 1
    assert r.state == release.DROPPED and n <= 31
    r.restart()  # moving out as it should: no early drop
    x = 12.0
    for _ in range(60):
        x -= 0.1
        _rel(r, x, True, 2.0 * x, True)
    assert r.state == release.DRIVING


def _signed(a, typ, counter, inner=b""):
    return link.body(typ, link.sign(a.hmac, a.nonce, typ, counter, inner))


def test_first_secret_needs_maintenance_and_a_new_secret_a_new_nonce():
    from core import service
    from core.app import MODE_MAINTENANCE

    root = _root("provision2")
    for f in ("secret.bin",):
        try:
            os.remove(root + "/" + f)
        except OSError:
            pass
    b = FakeBoard(root)
    app = App(b, cfg(mode="button"))
    ln = _Link()
    ln.auth = app.auth
    key = bytes(range(32))
    body = link.body(link.PROVISION, key)
    service.handle(app, ln, link.PROVISION, body, 2, len(body))
    assert ln.sent[-1] == ("nak", link.PROVISION, link.R_DENIED)  # no physical presence
    assert app.auth.hmac is None
    app.mode = MODE_MAINTENANCE
    nonce = app.auth.nonce
    app.auth.last = 77
    service.handle(app, ln, link.PROVISION, body, 2, len(body))
    assert ln.sent[-1] == ("ack", link.PROVISION)
    assert app.auth.hmac is not None and app.auth.nonce != nonce and app.auth.last == 0
    app.seclog.flush()
    with open(root + "/security.log") as f:
        text = f.read()
    assert "refused over usb: not in maintenance" in text and "device secret set" in text


def test_a_replay_recorded_before_a_reprovision_is_refused():
    root = _root("reprov")
    a = link.Auth(root)
    a.provision(bytes(range(32)))
    recorded = _signed(a, link.TENDON, 5, b"\x84\x03")
    assert a.check(recorded, len(recorded))[0] == 0
    a.provision(bytes(range(32)))  # the same key again: counters restart, the nonce too
    assert a.check(recorded, len(recorded))[0] == link.R_UNAUTH


def test_a_counter_run_high_rotates_the_nonce_instead_of_locking_out():
    root = _root("rotate")
    a = link.Auth(root)
    a.provision(bytes(range(32)))
    top = _signed(a, link.KEEPALIVE, 0xFFFFFFFF)
    assert a.check(top, len(top))[0] == 0
    again = _signed(a, link.KEEPALIVE, 0xFFFFFFFF)
    assert a.check(again, len(again))[0] == link.R_REPLAY  # nothing above 2**32-1 ...
    old = a.nonce
    assert a.hello() != old and a.last == 0  # ... so the next HELLO starts a new nonce
    fresh = _signed(a, link.KEEPALIVE, 1)
    assert a.check(fresh, len(fresh))[0] == 0


def test_an_unproved_ble_host_gets_no_health_data():
    root = _root("bleauth")
    a = link.Auth(root)
    a.provision(bytes(range(32)))
    got = []
    ble = link.Link("ble", lambda w: None, a, lambda ln, t, b, s, e: got.append(t), False)
    usb = link.Link("usb", lambda w: None, a, lambda ln, t, b, s, e: got.append(t), True)
    for typ in link.PRIVATE:
        body = link.body(typ, b"stroke_mm" if typ == link.CONFIG_GET else bytes(4))
        ble._message(body, len(body))
        usb._message(body, len(body))
    assert got == list(link.PRIVATE)  # USB (physical access) answered, BLE did not
    proof = _signed(a, link.AUTH, 1)
    ble._message(proof, len(proof))
    assert ble.authed and got[-1] == link.AUTH
    body = link.body(link.CONFIG_GET, b"stroke_mm")
    ble._message(body, len(body))
    assert got[-1] == link.CONFIG_GET
