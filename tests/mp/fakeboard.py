"""A board for core tests that runs under CPython and MicroPython alike.

Time moves only in sleep_until; the tendon is an ideal velocity source (15 mm/s at full
duty) and the load cell reads a force the test sets. Enough to exercise the core's
decisions without the emulator.
"""
import os


class FakeCell:
    def __init__(self, counts_per_n=21894.0):
        self.counts_per_n = counts_per_n
        self.force = 0.0
        self.value = None  # when set, read() returns this instead (bad input tests)
        self.silent = False
        self.reads = 0

    def ready(self):
        return not self.silent

    def read(self):
        self.reads += 1
        if self.value is not None:
            return self.value
        return int(self.force * self.counts_per_n)


class FakeBoard:
    PROFILE = "esp32s3"
    COUNTS_PER_MM = 200.0

    def __init__(self, root=None):
        self.ROOT = root or tmpdir()
        self.t = 0
        self.x = 0.0
        self.duty = 0
        self.duties = []
        self.pressed = False
        self.jammed = False
        self.loadcell = FakeCell()
        self.lines = []
        self.records = []
        self.handler = None
        self.myo_mode = None
        self.hooks = []  # (t_us, fn) run once when time passes t_us

    def ticks_us(self):
        return self.t & 0x3FFFFFFF

    def sleep_until(self, t):
        d = ((t - self.ticks_us() + 0x20000000) & 0x3FFFFFFF) - 0x20000000
        if d > 0:
            if not self.jammed:
                self.x += 15.0 * self.duty / 1000.0 * d / 1e6
                if self.x < 0.0:
                    self.x = 0.0
            self.t += d
        for h in list(self.hooks):
            if self.t >= h[0]:
                self.hooks.remove(h)
                h[1]()

    def motor(self, duty):
        self.duty = duty
        self.duties.append(duty)

    def encoder(self):
        return int(self.x * self.COUNTS_PER_MM)

    def button(self):
        return self.pressed

    def led(self, state):
        pass

    def myo_start(self, mode, handler):
        self.myo_mode = mode
        self.handler = handler

    def telemetry(self, rec):
        self.records.append(bytes(rec))

    def console(self, line):
        self.lines.append(line)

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
