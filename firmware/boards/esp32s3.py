"""Shipping board: ESP32-S3 (DevKitC-1 style), flashed as `board.py`.

Implements docs/board-interface.md with the MicroPython esp32 port (v1.28.0):
machine.PWM on a DRV8833-style H-bridge, machine.Encoder (a PCNT unit) on the motor
encoder, a MOSFET driving the spool clutch's coil, the HX711 driver on two pins, a
pulled-up push button, one WS2812 status LED, the hardware watchdog (machine.WDT), the
NimBLE radio (`bluetooth`) and the USB CDC port for the host link, written by a thread
of its own so that a host that stops reading never blocks the control loop.
"""

import _thread
import select
import sys
import time

import machine
import micropython
import neopixel
from machine import PWM, WDT, Encoder, Pin
from micropython import const

from core import mechanics, status
from drivers.hx711 import HX711
from drivers.usbtx import TxRing

# GPIO numbers. Avoided: strapping pins 0/3/45/46, USB 19/20, flash and octal PSRAM 26..37.
# Swap MOTOR_IN1/MOTOR_IN2 if positive duty extends instead of retracting, and ENC_A/ENC_B
# if the count runs backwards (it must grow while retracting).
MOTOR_IN1 = const(4)  # H-bridge input 1: PWM here drives the motor towards retraction
MOTOR_IN2 = const(5)  # H-bridge input 2
ENC_A = const(6)  # encoder channel A
ENC_B = const(7)  # encoder channel B
HX_DOUT = const(15)  # HX711 DOUT
HX_SCK = const(16)  # HX711 PD_SCK
BUTTON = const(17)  # push button to GND, internal pull-up: low while held
LED = const(48)  # on-board WS2812 (GPIO48 on DevKitC-1 v1.0, GPIO38 on v1.1)
CLUTCH = const(8)  # clutch coil MOSFET gate; a 10k pull-down keeps it open in reset

_PWM_HZ = const(20_000)  # above hearing; the ESP32 LEDC still gives ~11 bit at 20 kHz
_ENC_PCNT = const(0)  # PCNT unit (the S3 has four)
_ENC_FILTER_NS = const(1000)  # glitch filter; edges are >= ~150 us apart at full speed
_DUTY_MAX = const(1000)
_U16 = const(65535)
_SLEEP_MS_FROM = const(2000)  # waits at least this long yield to FreeRTOS via sleep_ms

# Status LED colour (R, G, B) per core.status state, kept dim; anything else shows white.
_COLOURS = {
    status.BOOT: (12, 12, 12),  # white
    status.EMG: (0, 24, 0),  # green: EMG control
    status.BUTTON: (0, 0, 32),  # blue: button control
    status.HOST: (16, 0, 24),  # violet: host in charge
    status.SAFE: (24, 10, 0),  # amber: motor held safe
    status.FAULT_MODEL: (40, 0, 0),  # red: model refused
}
_UNKNOWN = (24, 24, 24)
_TX_RING = const(2048)
_TX_CHUNK = const(256)
_CPU_HZ = const(240_000_000)  # the port boots at 160 MHz; the cost model assumes 240


def device_id() -> bytes:
    """This chip's id, 8 bytes (from its eFuse MAC): INFO's, and what a package names."""
    uid = machine.unique_id()
    return bytes(8 - len(uid)) + uid if len(uid) < 8 else uid[-8:]


_board = None  # the Board, once made: reset() puts its outputs in the safe state first


def reset(why=None) -> None:
    """main.py's last resort (REVIEW11 R11-10): whatever escaped the app, motor off and
    clutch open, then a hard reset (its pins float to the same: the clutch gate's pull-down
    opens it). Never returns: the REPL the port would run after main.py never starts."""
    b = _board
    if b is not None:
        try:
            b.motor(0)
            b.clutch(False)
        except BaseException:
            pass
    try:
        print("RESET after %r" % (why,))
    except BaseException:
        pass
    machine.reset()


class Board:
    PROFILE = "esp32s3"
    ROOT = "/"

    # The 12 CPR encoder counted on both edges of both channels (phases=4 below), the
    # 210:1 gearbox and the 4 mm spool: core.mechanics, shared with the emulator's plant.
    COUNTS_PER_MM = mechanics.COUNTS_PER_MM

    # Microseconds, wrapping with period 2**30 exactly as the core expects.
    ticks_us = staticmethod(time.ticks_us)

    def __init__(self) -> None:
        global _board
        # Motor off (coast) and clutch open before anything else can fail.
        self._in1 = PWM(Pin(MOTOR_IN1, Pin.OUT, value=0), freq=_PWM_HZ, duty_u16=0)
        self._in2 = PWM(Pin(MOTOR_IN2, Pin.OUT, value=0), freq=_PWM_HZ, duty_u16=0)
        self._clutch = Pin(CLUTCH, Pin.OUT, value=0)
        _board = self
        machine.freq(_CPU_HZ)
        self._wdt: WDT | None = None
        self._cause = machine.reset_cause()
        # machine.Encoder wraps an esp32.PCNT unit: hardware 4x quadrature decoding, and
        # its IRQ extends the 16-bit counter on overflow, so value() is a full signed int.
        self._enc = Encoder(
            _ENC_PCNT,
            Pin(ENC_A, Pin.IN, Pin.PULL_UP),
            Pin(ENC_B, Pin.IN, Pin.PULL_UP),
            phases=4,
            filter_ns=_ENC_FILTER_NS,
        )
        # Each SCK pulse runs with IRQs off so it cannot stretch past 60 us (see the driver).
        self.loadcell = HX711(
            Pin(HX_DOUT, Pin.IN),
            Pin(HX_SCK, Pin.OUT, value=0),
            128,
            (machine.disable_irq, machine.enable_irq),
        )
        self._button = Pin(BUTTON, Pin.IN, Pin.PULL_UP)
        self._np = neopixel.NeoPixel(Pin(LED, Pin.OUT), 1)
        self._led = -1
        self.led(status.BOOT)
        self.DEVICE_ID = device_id()
        self._raw = False
        self._binary()  # before main.py's first line could be interrupted
        self._poll = select.poll()
        self._poll.register(sys.stdin, select.POLLIN)
        self._tx = TxRing(_TX_RING)
        _thread.stack_size(4096)
        _thread.start_new_thread(self._usb_writer, ())

    def sleep_until(self, t: int) -> None:
        # On the esp32 port sleep_us busy-waits but runs scheduled callbacks (BLE, pin IRQs)
        # while doing so; sleep_ms also lets other FreeRTOS tasks run. Neither passes t.
        d = time.ticks_diff(t, time.ticks_us())
        if d >= _SLEEP_MS_FROM:
            time.sleep_ms(d // 1000 - 1)
            d = time.ticks_diff(t, time.ticks_us())
        if d > 0:
            time.sleep_us(d)

    def motor(self, duty: int) -> None:
        # DRV8833 style: PWM on one input, the other low (fast decay); both low = coast.
        if duty > 0:
            if duty > _DUTY_MAX:
                duty = _DUTY_MAX
            self._in2.duty_u16(0)
            self._in1.duty_u16(duty * _U16 // _DUTY_MAX)
        elif duty < 0:
            if duty < -_DUTY_MAX:
                duty = -_DUTY_MAX
            self._in1.duty_u16(0)
            self._in2.duty_u16(-duty * _U16 // _DUTY_MAX)
        else:
            self._in1.duty_u16(0)
            self._in2.duty_u16(0)

    def clutch(self, engaged: bool) -> None:
        self._clutch.value(1 if engaged else 0)

    def wdt_start(self, timeout_ms: int) -> None:
        self._wdt = WDT(timeout=timeout_ms)  # cannot be stopped: a hung loop resets

    def wdt_feed(self) -> None:
        if self._wdt is not None:
            self._wdt.feed()

    def reset_cause(self) -> str:
        return "watchdog" if self._cause == machine.WDT_RESET else "power-on"

    def encoder(self) -> int:
        return self._enc.value()

    def button(self) -> bool:
        return not self._button.value()  # raw level, active low; no debouncing here

    def led(self, state: int) -> None:
        if state == self._led:
            return
        self._led = state
        self._np[0] = _COLOURS.get(state, _UNKNOWN)
        self._np.write()

    def ble(self):
        import bluetooth

        return bluetooth, bluetooth.BLE()

    # USB CDC carries the host link's binary frames only: log lines travel inside them
    # (LOG_LINE), so console() writes nothing of its own. Ctrl-C (0x03) is a data byte
    # there, never the REPL's break key: a shipping device has no REPL (the secret, the
    # packages and the firmware would all be a Ctrl-C away). The REPL comes back only in
    # maintenance mode (the button held at power-on), when the host asks for it (REPL
    # message, core.service): repl() below, after the app has left its loop.

    def _binary(self) -> None:
        if not self._raw:
            micropython.kbd_intr(-1)
            self._raw = True

    def repl(self) -> None:
        """Maintenance only: give the USB port back to the REPL (mpremote flashes then)."""
        self.motor(0)
        self.clutch(False)
        micropython.kbd_intr(3)

    def serial_write(self, data) -> int:
        self._binary()
        return self._tx.put(data)  # never blocks; _usb_writer sends it

    def _usb_writer(self) -> None:
        """Drains the TX ring into the CDC port. Its write blocks up to 500 ms while a host
        holds the port open without reading; this thread waits then, the loop does not
        (the write releases the GIL while it waits for the host)."""
        out = bytearray(_TX_CHUNK)
        mv = memoryview(out)
        write = sys.stdout.buffer.write
        while True:
            n = self._tx.take(out, _TX_CHUNK)
            if n:
                write(mv[:n])
            else:
                time.sleep_ms(2)

    def serial_read(self, buf) -> int:
        self._binary()
        n = 0
        stdin = sys.stdin.buffer
        while n < len(buf) and self._poll.poll(0):
            b = stdin.read(1)
            if not b:
                break
            buf[n] = b[0]
            n += 1
        return n

    def console(self, line: str) -> None:
        pass

    def append(self, path: str, text: str) -> int:
        """Append to a file on the flash (LittleFS); returns its size after."""
        with open(path, "a") as f:
            f.write(text)
            return f.seek(0, 2)
