"""HX711 24-bit load-cell ADC, bit-banged on two pins.

`dout` and `sck` are Pin-like: `value()` reads, `value(v)` writes (machine.Pin on the
device, emulated pins in the emulator and the tests). No allocation per read.

Protocol (HX711 datasheet): DOUT goes low when a conversion is ready. Each SCK pulse shifts
one bit out on DOUT, MSB first, valid from the rising edge until the next one; 24 data bits
are two's complement. Extra pulses after the 24th select channel and gain of the *next*
conversion: 1 -> A/128, 2 -> B/32, 3 -> A/64. DOUT returns high after the last pulse.

Timing rule: SCK held high for more than 60 us powers the chip down (on SCK low it resets
and needs about four conversions to settle), so a pulse must never be stretched. On a busy
ESP32 an interrupt or a FreeRTOS task switch between the two edges is enough to do that.
On the device pass `irq_guard=(machine.disable_irq, machine.enable_irq)`: every SCK pulse
then runs with IRQs off, which bounds the high time to a few microseconds while keeping
IRQ latency at one pulse (not the ~27 pulses of a whole read), so BLE keeps up. Emulated
pins need no guard. MicroPython only runs scheduled callbacks on branches, so the two edges
are written back to back with no branch between them.
"""

from micropython import const

_BITS = const(24)
_SIGN = const(0x800000)
_SPAN = const(0x1000000)

# SCK pulses after the 24 data bits, per gain (128 and 64 are channel A, 32 is channel B).
_PULSES = {128: 1, 64: 3, 32: 2}


def _irq_off() -> int:
    return 0


def _irq_on(state: int) -> None:
    pass


class HX711:
    def __init__(self, dout, sck, gain: int = 128, irq_guard: tuple | None = None) -> None:
        self._dout = dout
        self._sck = sck
        if irq_guard is None:
            irq_guard = (_irq_off, _irq_on)
        self._off = irq_guard[0]
        self._on = irq_guard[1]
        self.gain = 128
        self._extra = 1
        self.set_gain(gain)
        sck.value(0)  # SCK low also powers the chip up

    def set_gain(self, gain: int) -> None:
        """Gain of the conversion after the next read (the chip latches it at read time)."""
        if gain not in _PULSES:
            raise ValueError("gain must be 128, 64 or 32")
        self.gain = gain
        self._extra = _PULSES[gain]

    def ready(self) -> bool:
        return not self._dout.value()

    def read(self) -> int | None:
        """The latest conversion as a signed 24-bit int, or None if none is ready."""
        dout = self._dout
        if dout.value():
            return None
        sck = self._sck
        off = self._off
        on = self._on
        v = 0
        for _ in range(_BITS):
            s = off()
            sck.value(1)
            sck.value(0)
            on(s)
            v = (v << 1) | dout.value()
        for _ in range(self._extra):
            s = off()
            sck.value(1)
            sck.value(0)
            on(s)
        if v & _SIGN:
            v -= _SPAN
        return v

    def power_down(self) -> None:
        """Hold SCK high; the chip sleeps after 60 us. `power_up()` wakes it (and resets)."""
        self._sck.value(0)
        self._sck.value(1)

    def power_up(self) -> None:
        self._sck.value(0)
