"""HX711 driver cases against a fake chip; plain asserts, runs under CPython and MicroPython.

`tests/test_hx711.py` runs these under CPython, and under the MicroPython unix port via
`tests/mp/run.py hx711_cases` (with `firmware` on MICROPYPATH).
"""

import micropython

from drivers.hx711 import HX711

_GAIN_BY_EXTRA = {1: 128, 2: 32, 3: 64}


class FakeChip:
    """The chip side of the two wires.

    DOUT is low while a conversion is ready. Every SCK rising edge shifts the next bit of
    the 24-bit word onto DOUT (MSB first); pulses 25..27 drive DOUT high and their count
    sets the gain of the next conversion, latched when the next conversion starts.
    """

    def __init__(self):
        self.sck = 1  # powered down until the driver pulls SCK low
        self.dout = 1
        self.word = 0
        self.pulses = 0
        self.gain = 128  # gain of the conversion being read out
        self.history = []  # SCK pulse count of every finished read-out
        self.ops_while_high = 0  # pin accesses while SCK was high (stretched pulses)
        self.irq_off = False
        self.unguarded_edges = 0

    def convert(self, value):
        """Finish the previous read-out (if any) and make a new conversion ready."""
        if self.pulses:
            self.history.append(self.pulses)
            extra = self.pulses - 24
            if extra in _GAIN_BY_EXTRA:
                self.gain = _GAIN_BY_EXTRA[extra]
        self.pulses = 0
        self.word = value & 0xFFFFFF
        self.dout = 0

    def edge(self, level):
        if not self.irq_off:
            self.unguarded_edges += 1
        if level and not self.sck:
            self.pulses += 1
            if self.pulses <= 24:
                self.dout = (self.word >> (24 - self.pulses)) & 1
            else:
                self.dout = 1
        elif level and self.sck:
            self.ops_while_high += 1
        self.sck = level


class DoutPin:
    def __init__(self, chip):
        self.chip = chip

    def value(self, v=None):
        assert v is None, "driver wrote DOUT"
        if self.chip.sck:
            self.chip.ops_while_high += 1
        return self.chip.dout


class SckPin:
    def __init__(self, chip):
        self.chip = chip

    def value(self, v=None):
        if v is None:
            return self.chip.sck
        self.chip.edge(1 if v else 0)


class Guard:
    """Stands in for (machine.disable_irq, machine.enable_irq); counts without allocating."""

    def __init__(self, chip):
        self.chip = chip
        self.offs = 0

    def off(self):
        assert not self.chip.irq_off, "nested disable_irq"
        self.chip.irq_off = True
        self.offs += 1
        return 7

    def on(self, state):
        assert state == 7, "enable_irq got a foreign state"
        self.chip.irq_off = False


def make(gain=128, guard=False):
    chip = FakeChip()
    g = Guard(chip) if guard else None
    hx = HX711(DoutPin(chip), SckPin(chip), gain, (g.off, g.on) if g else None)
    return chip, hx, g


def read_value(value, gain=128):
    chip, hx, _ = make(gain)
    chip.convert(value)
    return hx.read()


def test_init_pulls_sck_low():
    chip, _, _ = make()
    assert chip.sck == 0
    assert chip.pulses == 0


def test_positive():
    assert read_value(0x123456) == 0x123456
    assert read_value(1) == 1
    assert read_value(0) == 0


def test_negative():
    assert read_value(-1) == -1
    assert read_value(-12345) == -12345
    assert read_value(0xFFFFFF) == -1


def test_extremes():
    assert read_value(0x7FFFFF) == 8388607
    assert read_value(0x800000) == -8388608
    assert read_value(0x800001) == -8388607


def test_bit_patterns():
    for bit in range(24):
        expect = 1 << bit
        if expect & 0x800000:
            expect -= 0x1000000
        got = read_value(1 << bit)
        assert got == expect, f"bit {bit}: {got!r}"
    assert read_value(0xAAAAAA) == 0xAAAAAA - 0x1000000
    assert read_value(0x555555) == 0x555555


def test_not_ready():
    chip, hx, _ = make()
    assert not hx.ready()
    assert hx.read() is None
    assert chip.pulses == 0, "clocked a chip that was not ready"


def test_ready_then_consumed():
    chip, hx, _ = make()
    chip.convert(42)
    assert hx.ready()
    assert hx.read() == 42
    assert not hx.ready(), "DOUT should be high after the gain pulses"
    assert hx.read() is None
    chip.convert(-42)
    assert hx.read() == -42


def test_gain_pulse_counts():
    for gain, pulses in ((128, 25), (64, 27), (32, 26)):
        chip, hx, _ = make(gain)
        chip.convert(5)
        assert hx.read() == 5
        assert chip.pulses == pulses, f"gain {gain}: {chip.pulses} pulses"
        chip.convert(6)
        assert chip.gain == gain, f"gain {gain} latched as {chip.gain}"
        assert hx.read() == 6
        assert chip.history == [pulses]


def test_set_gain_applies_to_next_conversion():
    chip, hx, _ = make()
    chip.convert(1)
    hx.set_gain(64)
    assert hx.gain == 64
    assert hx.read() == 1
    chip.convert(2)
    assert chip.gain == 64
    hx.set_gain(32)
    assert hx.read() == 2
    chip.convert(3)
    assert chip.gain == 32
    assert chip.history == [27, 26]


def test_bad_gain():
    for gain in (0, 1, 16, 256):
        try:
            make(gain)
        except ValueError:
            continue
        raise AssertionError(f"gain {gain} accepted")


def test_pulses_not_stretched():
    chip, hx, _ = make()
    chip.convert(0x7FFFFF)
    hx.read()
    assert chip.ops_while_high == 0, "pin access while SCK high"
    assert chip.sck == 0


def test_irq_guard_wraps_every_pulse():
    chip, hx, g = make(64, guard=True)
    chip.unguarded_edges = 0  # the power-up SCK write in __init__ is not a pulse
    chip.convert(-2)
    assert hx.read() == -2
    assert chip.unguarded_edges == 0, "SCK edge with IRQs on"
    assert g.offs == 27
    assert not chip.irq_off, "IRQs left disabled"


def test_power_down_up():
    chip, hx, _ = make()
    hx.power_down()
    assert chip.sck == 1
    hx.power_up()
    assert chip.sck == 0


def test_read_does_not_allocate():
    if not hasattr(micropython, "heap_lock"):
        return  # CPython shim: nothing to measure
    chip, hx, _ = make()
    chip.convert(-3)
    hx.read()  # warm up (first calls may intern or cache)
    chip.convert(-3)
    micropython.heap_lock()
    try:
        v = hx.read()
        r = hx.ready()
    finally:
        micropython.heap_unlock()
    assert v == -3
    assert not r
