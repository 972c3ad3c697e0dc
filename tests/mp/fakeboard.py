"""A board for core tests that runs under CPython and MicroPython alike.

Time moves only in sleep_until; the tendon is an ideal velocity source (15 mm/s at full
duty) while the clutch is engaged, and the hand pulls it home at 50 mm/s while it is
open; the load cell reads a force the test sets, with the few counts of noise a live
HX711 always has. Enough to exercise the core's decisions without the emulator.

What the control step calls (encoder, load cell, motor, serial) allocates nothing when
`record` is off, so a test can run App.step with the heap locked: the float physics is
computed in sleep_until (and again only when a test moved x or the force itself).
"""
import os
import sys
from array import array


class FakeCell:
    def __init__(self, counts_per_n=21894.0):
        self.counts_per_n = counts_per_n
        self.force = 0.0
        self.value = None  # when set, read() returns this instead (bad input tests)
        self.silent = False
        self.noise = 40  # counts, peak: a working HX711 is never exactly repeatable
        self.n_per_mm = 2.0  # the hand's resistance as the tendon retracts
        self.board = None
        self.reads = 0
        self._lcg = 12345
        self._seen = (None, None, None)  # (x, force, n_per_mm) the base was computed for
        self._base = 0

    def ready(self):
        return not self.silent

    def read(self):
        self.reads += 1
        if self.value is not None:
            return self.value
        self._lcg = (self._lcg * 75 + 74) % 65537  # small ints: no bignum per read
        dither = self._lcg % (2 * self.noise + 1) - self.noise if self.noise else 0
        return self.base() + dither

    def base(self):
        """The noiseless conversion of the force and the hand at the board's x, computed
        again only when one of them is a new object (floats are heap objects)."""
        x = self.board.x if self.board is not None else None
        s = self._seen
        if x is not s[0] or self.force is not s[1] or self.n_per_mm is not s[2]:
            hand = self.n_per_mm * x if x is not None else 0.0
            self._base = int((self.force + hand) * self.counts_per_n)
            self._seen = (x, self.force, self.n_per_mm)
        return self._base


class FakeCentral:
    """Stands in for drivers.myo_central when a test feeds payloads itself."""

    def __init__(self, up=True):
        self.up = up

    def poll(self, now):
        return 5 if self.up else 6

    def streaming(self):
        return self.up


class FakeBoard:
    PROFILE = "esp32s3"
    COUNTS_PER_MM = 200.0
    DEVICE_ID = b"\x01\x02\x03\x04\x05\x06\x07\x08"

    def __init__(self, root=None):
        self.ROOT = root or tmpdir()
        self.t = 0
        self.x = 0.0
        self.duty = 0
        self.duties = array("h")  # every duty given (2 bytes each: long tests fit the heap)
        self.engaged = False
        self.wdt_ms = 0
        self.feeds = 0
        self.cause = "power-on"
        self.pressed = False
        self.jammed = False
        self.loadcell = FakeCell()
        self.loadcell.board = self
        self.record = True  # keep every duty and TX chunk (off: heap-locked tests)
        self.tx_bytes = 0
        self.last_tx = bytearray(256)  # the newest chunk written, also when not recording
        self.last_tx_n = 0
        self._counts = 0
        self._x_counted = None  # the x object _counts was computed for
        self.lines = []
        self.tx = []  # chunks written (small blocks: no large contiguous buffer to grow)
        self.rx = b""
        self.handler = None
        self.myo_mode = None
        self.hooks = []  # (t_us, fn) run once when time passes t_us

    def ticks_us(self):
        return self.t & 0x3FFFFFFF

    def sleep_until(self, t):
        d = ((t - self.ticks_us() + 0x20000000) & 0x3FFFFFFF) - 0x20000000
        if d > 0:
            if not self.engaged:
                self.x -= 50.0 * d / 1e6  # the hand's tone pays the free spool out
            elif not self.jammed:
                self.x += 15.0 * self.duty / 1000.0 * d / 1e6
            if self.x < 0.0:
                self.x = 0.0
            self.t += d
        self._count()  # the physics in floats here, so the step reads integers
        self.loadcell.base()
        for h in list(self.hooks):
            if self.t >= h[0]:
                self.hooks.remove(h)
                h[1]()

    def motor(self, duty):
        self.duty = duty
        if self.record:
            self.duties.append(duty)

    def clutch(self, engaged):
        self.engaged = bool(engaged)

    def wdt_start(self, ms):
        self.wdt_ms = ms

    def wdt_feed(self):
        self.feeds += 1

    def reset_cause(self):
        return self.cause

    def repl(self):
        self.repl_given = True

    def encoder(self):
        return self._count()

    def _count(self):
        if self.x is not self._x_counted:  # a test or sleep_until moved the tendon
            self._counts = int(self.x * self.COUNTS_PER_MM)
            self._x_counted = self.x
        return self._counts

    def button(self):
        return self.pressed

    def led(self, state):
        pass

    def ble(self):
        raise OSError(19)  # no radio on this board: tests attach FakeCentral

    def serial_write(self, data):
        n = len(data)
        self.tx_bytes += n
        if n <= len(self.last_tx):
            self.last_tx[:n] = data
            self.last_tx_n = n
        if self.record:
            self.tx.append(bytes(data))
        return n

    def serial_read(self, buf):
        if not self.rx:
            return 0
        n = min(len(buf), len(self.rx))
        mv = memoryview(self.rx)
        buf[:n] = mv[:n]
        rest = mv[n:]  # a flood's kilobytes stay where they are: no copy a step
        self.rx = rest if len(rest) > 1024 else bytes(rest)
        return n

    def attach(self, app, up=True):
        """Let the test act as the armband: payloads go to app's IRQ handler."""
        app.myo = FakeCentral(up)
        self.handler = app._on_notify

    def console(self, line):
        self.lines.append(line)

    def append(self, path, text):
        # as MicroPython writes a str: a lone surrogate (a JSON "\ud800" in a refused
        # config key, logged) as its three UTF-8 bytes, where CPython's codec would raise
        kw = {"errors": "surrogatepass"} if sys.implementation.name == "cpython" else {}
        with open(path, "a", **kw) as f:
            f.write(text)
            return f.seek(0, 2)

    def records(self):
        """Telemetry records the app framed onto the serial link."""
        from core import frames, link

        d = frames.Decoder()
        out = []
        for chunk in self.tx:
            for b in chunk:
                n = d.feed(b)
                if n >= 2 and d.body[1] == link.TELEMETRY:
                    out.append(bytes(d.body[2:n]))
        return out

    def logged(self, word):
        return [ln for ln in self.lines if word in ln]


def tmpdir():
    base = os.getenv("ORTHO_TMP") or "/tmp/ortho_cases"
    try:
        os.mkdir(base)
    except OSError:
        pass
    return base


class LCG:
    """Deterministic numbers, identical on both interpreters."""

    def __init__(self, seed=1):
        self.s = seed

    def next(self, n):
        self.s = (self.s * 1103515245 + 12345) & 0x7FFFFFFF
        return self.s % n


def raises(exc, fn, *args):
    try:
        fn(*args)
    except exc:
        return True
    raise AssertionError("%s not raised" % exc.__name__)


def cfg(**kw):
    """The firmware's defaults with a test's changes."""
    from core.config import DEFAULTS

    c = dict(DEFAULTS)
    c.update(kw)
    return c


def fresh(name):
    """An empty flash folder for one test (its package/ emptied too)."""
    root = FakeBoard().ROOT + "/" + name
    try:
        os.mkdir(root)
    except OSError:
        pass
    for d in (root + "/package", root):
        try:
            for f in os.listdir(d):
                try:
                    os.remove(d + "/" + f)
                except OSError:
                    pass
        except OSError:
            pass
    return root


class FakeBle:
    """A BLE stack's GATT server side: what gatts_notify was given (no heap per call)."""

    def __init__(self):
        self.sent = bytearray(2048)
        self.n = 0

    def config(self, **kw):
        pass

    def gatts_register_services(self, services):
        return ((1, 2),)

    def gap_advertise(self, interval, adv):
        pass

    def gatts_notify(self, conn, handle, data):
        n = len(data)
        self.sent[self.n:self.n + n] = data
        self.n += n


class FakeBt:
    def UUID(self, s):
        return s
