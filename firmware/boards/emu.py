"""Emulated board: the firmware's side of the lockstep link to hil/ (see
docs/board-interface.md). The emulator owns time; this board moves forward in
sleep_until, by sending one sync and blocking for one reply.

It is meant to be no kinder than the ESP32-S3:
- computation takes time: with a cost factor (ORTHO_COST_FACTOR, hil/cost.py) the clock
  advances during a step by the CPU time this interpreter spent times the factor, and
  the sync reports when each motor or clutch command was given;
- radio events interrupt the step: the reply carries the events of the coming period too,
  and with a cost factor each is delivered when the clock passes its time, at the next
  board call: the clock, the motor, the encoder, the USB port, every HX711 clock edge
  (dozens of points per step). Not between arbitrary bytecodes as NimBLE's task can on
  the device: a timer thread doing that slowed this 32-bit unix port 44x (its GIL hands
  over in milliseconds), so the firmware keeps the IRQ side lock-free by construction
  (core.ringbuf, drivers.ble_link) instead of relying on where interrupts fall;
- the USB port is a FIFO the host may stop reading (tx room in each reply); output goes
  through drivers.usbtx like on the device, and what does not fit stays queued;
- a hardware watchdog, a clutch, fault injection at the pins (HX711, encoder) and hangs.
"""
import os
import struct
import time

from micropython import const

from core import mechanics, ticks
from drivers.hx711 import HX711
from drivers.usbtx import TxRing

_SYNC = const(0x53)
_REPLY = const(0x52)
_MASK = const(0x3FFFFFFF)
_REPLY_HEAD = "<BIiBBiHBH"
_REPLY_HEAD_LEN = const(20)
_SYNC_FMT = "<BIIhBBIHBH"  # tag, t_wake, t_sent, duty, led, clutch, t_fed, wdt_ms, n_act, n_req
_SYNC_HEAD = const(22)
_ACT = const(7)  # u32 t, i16 duty, u8 clutch
_ACT_MAX = const(8)
_REQ_MAX = const(512)
_TX_MAX = const(2048)
_RX_MAX = const(512)
_PENDING_MAX = const(24)
_EV_SLOT = const(40)  # an event's bytes kept in place: a notification is 20, a scan 40
_PIN_DEVICE_US = const(2)  # one machine.Pin access on the ESP32-S3 (an estimate)
_STALL_US = const(32)  # CPU us without a look at the clock: the host's, not the firmware's
# (emutime: the firmware's gaps end at 16 us, 99.9 % under 16; 1000 collections and heap
# walks here made 25 of 32 to 64 us, the host's rate; at 64 the 32 to 64 us holds, in
# bursts, made a control step 10x its work several times an hour)
_CALL_DEVICE_US = const(2)  # a board call's C side there: ticks, PWM, PCNT (an estimate)
_FLASH_WRITE_US = const(1500)  # a small LittleFS append on the ESP32-S3's flash ...
_FLASH_SECTOR = const(4096)  # ... and when it starts a new sector, its erase
_FLASH_ERASE_US = const(45000)  # (45 ms typical for a 4 KB sector, GD25Q/W25Q datasheets)

# reply fault bits (hil/rig.py sets them)
_F_HANG = const(1)  # the firmware stops here: a driver that never returns
_F_ENCODER_IO = const(2)  # encoder reads raise OSError (a bus error)
_F_CONSOLE_MEM = const(4)  # the console raises MemoryError (logging in a full heap)


class _Dout:
    """HX711 DOUT as the chip drives it: low while a conversion waits, then its bits
    MSB first, one per SCK rising edge."""

    def __init__(self, board):
        self.word = 0
        self.bit = -1  # -1: nothing to shift out
        self.stuck = False
        self._board = board

    def value(self, v=None):
        self._board.pin_calls += 1
        b = self.bit  # read 26 times a conversion by the bit-banged driver: the data first
        if 0 < b <= 24 and not self.stuck:
            return (self.word >> (24 - b)) & 1
        return 1 if self.stuck or b else 0  # 0: ready, before the first clock


class _Sck:
    def __init__(self, dout, board):
        self._dout = dout
        self._board = board
        self._level = 0

    def value(self, v=None):
        board = self._board
        board.pin_calls += 1
        board._poll_pending()  # a radio IRQ may fall between two clock edges
        if v:
            if not self._level:  # a rising edge shifts the next bit out
                d = self._dout
                b = d.bit
                if b >= 0:
                    d.bit = b + 1 if b < 24 else -1  # gain pulses: conversion consumed
                self._level = 1
        elif v is None:
            return self._level
        else:
            self._level = 0


# the cost model's diagnosis: each step's CPU us (pins included, host I/O and spans not)
# above ORTHO_COST_TRACE_US, appended to the file ORTHO_COST_TRACE names
_TRACE_PATH = os.getenv("ORTHO_COST_TRACE") or ""
_TRACE = open(_TRACE_PATH, "a") if _TRACE_PATH else None
_TRACE_US = int(os.getenv("ORTHO_COST_TRACE_US") or "300")
_CPU_MASK = const(0x1FFFFFF)  # CPU us wrap (33 s): small ints, even times the factor


class _Cpu:
    """This thread's CPU time in us, modulo 2**25; a step's share is a difference. The
    emulator's interpreter has `emutime` (hil/mp/cmod: CLOCK_THREAD_CPUTIME_ID, exact);
    an interpreter without it falls back to Linux's schedstat, which only moves at
    scheduler ticks (4 ms): right on average, but any one step may be charged 0 or 4 ms."""

    def __init__(self):
        try:
            import emutime  # type: ignore[import-not-found]

            self._exact = emutime.thread_cpu_us
            self._emutime = emutime
        except ImportError:
            self._exact = None
            self._emutime = None
            self._f = open("/proc/thread-self/schedstat", "rb")
            self._buf = bytearray(64)

    def guard(self):
        """Leave the host's stalls out from now on (emutime's stall guard)."""
        if self._emutime is not None:
            self._emutime.guard(_STALL_US)

    def stalls(self):
        return self._emutime.stalls() if self._emutime is not None else (0, 0)

    def gaps(self):
        return self._emutime.gaps() if self._emutime is not None else ()

    def us(self):
        if self._exact is not None:
            return self._exact() & _CPU_MASK
        f = self._f
        f.seek(0)
        n = f.readinto(self._buf)
        buf = self._buf
        end = 0
        while end < n and buf[end] != 32:
            end += 1
        v = 0
        for i in range(end - 3):  # the last 3 digits are ns
            v = (v * 10 + buf[i] - 48) & _CPU_MASK
        return v


def _irq(bluetooth, event, data, n):
    """One event to the firmware's handler. An exception there is the device's
    modbluetooth's to handle: printed, and the handler disabled (invoke_irq_handler)."""
    try:
        bluetooth._dispatch(event, data, n)
    except Exception as e:
        print("Unhandled exception in IRQ callback handler")
        import sys

        sys.print_exception(e)
        bluetooth._disable()


def device_id():
    """The emulated chip's id (the rig's ORTHO_DEVICE_ID): INFO's, what a package names."""
    return bytes.fromhex(os.getenv("ORTHO_DEVICE_ID") or "e0e0e0e0e0e00001")


RESET_EXIT = const(75)  # the process's exit status for machine.reset() (hil/rig.py)


def reset(why=None):
    """main.py's last resort (REVIEW11 R11-10), as on the board: the reason on the console,
    then the reset. The unix port has no machine.reset: the process ends with RESET_EXIT and
    the rig powers the board up again (its pins float meanwhile: motor off, clutch open).
    The emulator's own SystemExit (powered off, a broken link) ends it as it is."""
    if isinstance(why, SystemExit):
        raise why
    try:
        print("RESET after %r" % (why,))
    except BaseException:
        pass
    raise SystemExit(RESET_EXIT)


class Board:
    PROFILE = os.getenv("ORTHO_PROFILE") or "esp32s3"
    ROOT = "."
    COUNTS_PER_MM = mechanics.COUNTS_PER_MM

    def __init__(self):
        rx = os.getenv("ORTHO_EMU_RX")
        tx = os.getenv("ORTHO_EMU_TX")
        if rx is None or tx is None:
            raise SystemExit("emulated board needs ORTHO_EMU_RX/TX (run it from hil/)")
        fault = os.getenv("ORTHO_BOOT_FAULT")
        if fault:  # a test's: an exception escaping main.py
            raise RuntimeError("injected at boot: " + fault)
        # a test's firmware bug: the loop goes on but stops feeding the watchdog this many
        # us after power-on (ORTHO_WDT_STOPS_US; the flash can hold no code that runs)
        stops = os.getenv("ORTHO_WDT_STOPS_US")
        self._feed_stops = int(stops) if stops else -1
        erase = os.getenv("ORTHO_FLASH_ERASE_US")  # a slower flash chip than the typical
        self._erase_us = int(erase) if erase else _FLASH_ERASE_US
        self._rx = open("/dev/fd/" + rx, "rb")
        self._tx = open("/dev/fd/" + tx, "wb")
        self.DEVICE_ID = device_id()
        self._reset_cause = os.getenv("ORTHO_RESET_CAUSE") or "power-on"
        factor = float(os.getenv("ORTHO_COST_FACTOR") or "0")
        self._factor16 = int(factor * 16 + 0.5)  # integer arithmetic: no float per call
        self._cpu = _Cpu() if factor > 0 else None
        self._base = 0  # board ticks at the last reply
        self._mono = 0  # the latest ticks handed out: never less
        self._cpu0 = 0  # CPU us at the last reply
        self._pins0 = 0  # pin accesses at the last reply
        self._excluded = 0  # CPU us since then that stood for the device's C or nothing
        self._charged = 0  # device us charged instead (flash writes)
        self._irq_t = 0  # ticks an IRQ handler sees while it runs
        self._duty = 0
        self._clutch = 0
        self._led = 0
        self._enc = 0
        self._button = 1 if os.getenv("ORTHO_BUTTON") == "1" else 0  # held at power-on?
        self._faults = 0
        self.notify_credit = 0
        self._wdt_ms = 0
        self._fed = 0
        self._head = bytearray(_REPLY_HEAD_LEN)
        self._body = bytearray(512)
        self._req = bytearray(_SYNC_HEAD + _ACT * _ACT_MAX + _REQ_MAX + 4 + _TX_MAX)
        self._acts = 0
        self._req_len = 0
        self._req_n = 0
        self._reqs = bytearray(_REQ_MAX)
        self.tx = TxRing(_TX_MAX)
        self._tx_room = 0
        self._in = bytearray(_RX_MAX)
        self._in_len = 0
        self._in_pos = 0
        # radio events of the coming period, delivered when the clock passes them. Their
        # bytes stay in a slot of one buffer, reused as the device's stack reuses its
        # event buffer (what the handler is given is valid while it runs), so that the
        # emulation adds no garbage of its own to the firmware's heap figures
        self._pend_t = [0] * _PENDING_MAX
        self._pend_ev = [0] * _PENDING_MAX
        self._pend_len = [0] * _PENDING_MAX
        self._pend_slot = [0] * _PENDING_MAX
        self._pend: list = [None] * _PENDING_MAX  # an event too big for a slot: its bytes
        pool = memoryview(bytearray(_PENDING_MAX * _EV_SLOT))
        self._slots = [pool[i * _EV_SLOT:(i + 1) * _EV_SLOT] for i in range(_PENDING_MAX)]
        self._slot_next = 0
        self._pend_n = 0
        self._pend_i = 0
        self._dispatching = False
        self._in_sync = False
        # A pin access is a C call on the device (~2 us) and Python here: its emulation is
        # measured once and not charged at the bytecode factor (hil/cost.py)
        self.pin_calls = 0
        self._dout = _Dout(self)
        self.loadcell = HX711(self._dout, _Sck(self._dout, self))
        self._pin_emu_x16 = self._calibrate_pins() if self._cpu is not None else 0
        self._wall_due = 0  # host clock (time.ticks_us) when the next pending event can be due
        # what stands for the device's C (this board's bookkeeping, the emulated bluetooth
        # module) is timed and left out, each span charged the device's estimate instead
        self._depth = 0
        self._span_c = 0
        self.spans = 0
        self._spans0 = 0
        self._span_leak_x16 = self._calibrate_spans() if self._cpu is not None else 0

    # clock -------------------------------------------------------------------------

    def _now(self):
        """Board ticks: the last reply's, plus what this step's computation cost: its CPU
        time times the factor, with each emulated pin access charged as the device's."""
        if self._cpu is None:
            return self._base
        spent16 = (((self._cpu.us() - self._cpu0) & _CPU_MASK) - self._excluded) << 4
        pins = self.pin_calls - self._pins0
        spent16 -= pins * self._pin_emu_x16 + (self.spans - self._spans0) * self._span_leak_x16
        if spent16 < 0:
            spent16 = 0
        t = (self._base + (spent16 * self._factor16 >> 8) + pins * _PIN_DEVICE_US
             + self._charged) & _MASK
        if ticks.diff(t, self._mono) < 0:  # the pin correction's noise: time never goes back
            return self._mono
        self._mono = t
        return t

    def _calibrate_pins(self):
        """CPU us x16 one emulated pin access costs here."""
        sck = self.loadcell._sck

        def pins():
            for _ in range(100):
                sck.value(1)
                sck.value(0)

        x16 = self._least_x16(pins)
        self.pin_calls = 0
        return x16

    def _calibrate_spans(self):
        """CPU us x16 an empty span costs here beyond what it times (its own calls)."""
        def spans():
            for _ in range(200):
                self.span_in()
                self.span_out(0)

        x16 = self._least_x16(spans)
        self._excluded = self._charged = self.spans = 0
        return x16

    def _least_x16(self, two_hundred):
        """CPU us x16 of one of the 200 operations `two_hundred()` does, beyond what it
        excludes itself: the least of 9 runs (the host only ever adds time; an estimate too
        high would make the device look faster)."""
        cpu = self._cpu
        assert cpu is not None
        least = _CPU_MASK
        for _ in range(9):
            ex = self._excluded
            t = cpu.us()
            two_hundred()
            run = ((cpu.us() - t) & _CPU_MASK) - (self._excluded - ex)
            if run < least:
                least = run
        return (max(least, 0) << 4) // 200

    def ticks_us(self):
        if self._dispatching:
            return self._irq_t
        self.span_in()
        try:
            self._poll_pending()
            return self._now()
        finally:
            self.span_out(_CALL_DEVICE_US)

    def sleep_until(self, t):
        now = self._now()
        wake = t if ticks.diff(t, now) > 0 else now
        if self._pend_i < self._pend_n:
            self._deliver(wake)  # what arrives while it sleeps
        self._sync(wake, now)

    # actuators and sensors ------------------------------------------------------------

    def motor(self, duty):
        if duty != self._duty:
            self._duty = duty
            self._act()

    def clutch(self, engaged):
        c = 1 if engaged else 0
        if c != self._clutch:
            self._clutch = c
            self._act()

    def _act(self):
        """Record when an actuator changed, so the plant applies it at that instant."""
        self.span_in()
        try:
            self._record_act()
        finally:
            self.span_out(_CALL_DEVICE_US)

    def _record_act(self):
        t = self._now()
        if self._acts < _ACT_MAX:
            struct.pack_into("<IhB", self._req, _SYNC_HEAD + _ACT * self._acts, t,
                             self._duty, self._clutch)
            self._acts += 1
        else:  # more changes than slots in one step: the last one wins
            struct.pack_into("<IhB", self._req, _SYNC_HEAD + _ACT * (_ACT_MAX - 1), t,
                             self._duty, self._clutch)
        self._poll_pending()

    def encoder(self):
        if self._faults & _F_ENCODER_IO:
            raise OSError(5)
        self._call()
        return self._enc

    def button(self):
        self._call()
        return bool(self._button)

    def led(self, state):
        self._call()
        self._led = state

    def repl(self):
        """Maintenance: the app left its loop for mpremote. The emulator has no REPL: the
        board idles, motor off and clutch open, until it is switched off."""
        self.motor(0)
        self.clutch(False)
        print("REPL (maintenance): waiting for mpremote")
        while True:
            self.sleep_until(ticks.add(self._now(), 100000))

    def wdt_start(self, timeout_ms):
        self._wdt_ms = timeout_ms
        self._fed = self._now()
        if self._cpu is not None:  # the control loop runs: boot's long C calls are behind
            self._cpu.guard()

    def wdt_feed(self):
        self.span_in()
        try:
            now = self._now()
            if self._feed_stops < 0 or ticks.diff(now, self._feed_stops) < 0:
                self._fed = now
        finally:
            self.span_out(_CALL_DEVICE_US)

    def reset_cause(self):
        return self._reset_cause

    def ble(self):
        import bluetooth  # the emulated module installed beside this board

        bluetooth._attach(self)  # type: ignore[attr-defined]  # emulator-only hook
        return bluetooth, bluetooth.BLE()

    def radio(self, op, payload):
        """Called by the emulated bluetooth module: queue one request for the next sync."""
        n = len(payload)
        if self._req_len + 3 + n > len(self._reqs):
            raise OSError(12)  # ENOMEM: the controller's command queue is full
        struct.pack_into("<BH", self._reqs, self._req_len, op, n)
        self._reqs[self._req_len + 3:self._req_len + 3 + n] = payload
        self._req_len += 3 + n
        self._req_n += 1

    def serial_write(self, data):
        """Never blocks (drivers.usbtx): the sync drains what the host's FIFO takes. The
        ring's put is the device's own code (boards/esp32s3.py), charged as it runs."""
        self._call(0)
        return self.tx.put(data)

    def serial_read(self, buf):
        self._call()
        n = self._in_len - self._in_pos
        if n <= 0:
            return 0
        if n > len(buf):
            n = len(buf)
        buf[:n] = memoryview(self._in)[self._in_pos:self._in_pos + n]
        self._in_pos += n
        return n

    def console(self, line):
        if self._faults & _F_CONSOLE_MEM:
            raise MemoryError("memory allocation failed")
        c0 = self._cpu.us() if self._cpu is not None else 0
        print(line)
        self._host_io(c0, 0)  # the device has no console: the print costs it nothing

    def append(self, path, text):
        """A flash append: the host file I/O is not the device's; LittleFS's is charged
        instead (a small write, and a sector erase each FLASH_SECTOR bytes)."""
        c0 = self._cpu.us() if self._cpu is not None else 0
        with open(path, "a") as f:
            f.write(text)
            size = f.seek(0, 2)
        cost = _FLASH_WRITE_US
        if size // _FLASH_SECTOR != (size - len(text)) // _FLASH_SECTOR:
            cost += self._erase_us
        self._host_io(c0, cost)
        return size

    def _call(self, device_us=_CALL_DEVICE_US):
        """A board call's emulation: the radio events due, charged as the device's C."""
        self.span_in()
        try:
            self._poll_pending()
        finally:
            self.span_out(device_us)

    def span_in(self):
        """Entering code that stands for the device's C: not charged at the bytecode
        factor. Spans nest; the outermost one is timed."""
        if self._depth == 0 and self._cpu is not None:
            self._span_c = self._cpu.us()
        self._depth += 1

    def span_out(self, device_us):
        self._depth -= 1
        if self._depth == 0 and self._cpu is not None:
            self._excluded += (self._cpu.us() - self._span_c) & _CPU_MASK
            self._charged += device_us
            self.spans += 1

    def _host_io(self, c0, device_us):
        if self._cpu is not None:
            self._excluded += (self._cpu.us() - c0) & _CPU_MASK
            self._charged += device_us

    # radio events that arrive during a step ---------------------------------------------

    def _poll_pending(self):
        """Deliver what is due. The host's clock is read first (cheap): CPU time cannot
        have passed an event's time before wall time did, so most calls stop there."""
        if self._pend_i >= self._pend_n or self._cpu is None or self._dispatching:
            return
        if time.ticks_diff(time.ticks_us(), self._wall_due) < 0:
            return
        t = self._now()
        if ticks.diff(self._pend_t[self._pend_i], t) <= 0:
            self._deliver(t)
        self._plan()

    def _plan(self):
        """When, on the host's clock, the next pending event can be due at the earliest."""
        if self._pend_i < self._pend_n and self._cpu is not None:
            ahead = ticks.diff(self._pend_t[self._pend_i], self._now())
            wait = (ahead << 4) // self._factor16 if ahead > 0 else 0
            self._wall_due = time.ticks_add(time.ticks_us(), wait)  # type: ignore[assignment]

    def _deliver(self, t):
        """Run the IRQ handler for every pending event up to tick t, in order. A handler
        sees the later of its event's time and the moment it could run."""
        if self._dispatching or self._in_sync:
            return  # a handler calls the board, or a sync is replacing the pending list
        import bluetooth

        now = self._now()
        self._dispatching = True
        try:
            while self._pend_i < self._pend_n:
                i = self._pend_i
                t_ev = self._pend_t[i]
                if ticks.diff(t_ev, t) > 0:
                    break
                self._pend_i += 1
                self._irq_t = t_ev if ticks.diff(t_ev, now) > 0 else now
                depth = self._suspend()
                try:
                    self._fire(bluetooth, i)
                finally:
                    self._resume(depth)
        finally:
            self._dispatching = False

    def _fire(self, bluetooth, i):
        big = self._pend[i]
        if big is not None:
            self._pend[i] = None
            _irq(bluetooth, self._pend_ev[i], big, len(big))
        else:
            _irq(bluetooth, self._pend_ev[i], self._slots[self._pend_slot[i]],
                 self._pend_len[i])

    def _fire_now(self, t_ev, event, n):
        import bluetooth

        self._dispatching = True
        try:
            self._irq_t = t_ev
            _irq(bluetooth, event, self._body, n)
        finally:
            self._dispatching = False

    def _suspend(self):
        """Close the open span (an IRQ handler is the firmware's code, charged)."""
        depth = self._depth
        if depth:
            self._depth = 1
            self.span_out(0)
        return depth

    def _resume(self, depth):
        if depth:
            self._depth = 0
            self.span_in()
            self._depth = depth

    def _compact(self):
        """Keep the pending events not delivered yet, at the front."""
        k = 0
        for i in range(self._pend_i, self._pend_n):
            self._pend_t[k] = self._pend_t[i]
            self._pend_ev[k] = self._pend_ev[i]
            self._pend_len[k] = self._pend_len[i]
            self._pend_slot[k] = self._pend_slot[i]
            self._pend[k] = self._pend[i]
            k += 1
        for i in range(k, self._pend_n):
            self._pend[i] = None
        self._pend_i = 0
        self._pend_n = k

    # link ----------------------------------------------------------------------------

    def _sync(self, t_wake, t_sent):
        if self._faults & _F_HANG:
            while True:  # a driver that never returns: only the watchdog ends this
                pass
        self._in_sync = True
        try:
            self._exchange(t_wake, t_sent)
        finally:
            self._in_sync = False

    def _exchange(self, t_wake, t_sent):
        if _TRACE is not None and self._cpu is not None:
            spent = ((self._cpu.us() - self._cpu0) & _CPU_MASK) - self._excluded
            if spent > _TRACE_US:
                _TRACE.write("%d cpu=%d excl=%d pins=%d ev=%d\n" % (
                    self._base, spent, self._excluded, self.pin_calls - self._pins0,
                    self._pend_i))
        req = self._req
        struct.pack_into(_SYNC_FMT, req, 0, _SYNC, t_wake, t_sent, self._duty, self._led,
                         self._clutch, self._fed, self._wdt_ms, self._acts, self._req_n)
        end = _SYNC_HEAD + _ACT * self._acts
        if self._req_len:
            req[end:end + self._req_len] = memoryview(self._reqs)[:self._req_len]
            end += self._req_len
        # what the USB RX FIFO can take: the rig sends no more (the CDC NAKs the rest, and
        # the host's write waits: USB is flow-controlled, nothing is lost)
        if self._in_pos >= self._in_len:
            self._in_pos = self._in_len = 0
        struct.pack_into("<H", req, end, len(self._in) - self._in_len)
        end += 2
        n_tx = 0
        if self.tx.used():
            a, b = self.tx.chunks(self._tx_room)  # what the host's USB FIFO takes now
            n_tx = len(a) + len(b)
            req[end + 2:end + 2 + len(a)] = a
            req[end + 2 + len(a):end + 2 + n_tx] = b
        struct.pack_into("<H", req, end, n_tx)
        end += 2 + n_tx
        self._tx.write(req, end)  # one write per sync: one wake-up of the rig
        self.tx.drop(n_tx)
        self._acts = 0
        self._req_len = 0
        self._req_n = 0
        self._read_into(self._head, _REPLY_HEAD_LEN)
        tag, t_now, enc, button, hx_flags, hx_value, room, flt, n_events = struct.unpack(
            _REPLY_HEAD, self._head)
        if tag != _REPLY:
            raise SystemExit("emulator link out of step")
        self._enc = enc
        self._button = button
        self._tx_room = room
        self._faults = flt & 7
        self.notify_credit = flt >> 3  # what the BLE stack can still queue this period
        self._dout.stuck = bool(hx_flags & 2)
        if hx_flags & 1:
            self._dout.word = hx_value & 0xFFFFFF
            self._dout.bit = 0
        self._compact()
        body = self._body
        for _ in range(n_events):
            self._read_into(body, 7)
            t_ev = (body[0] | body[1] << 8 | body[2] << 16 | body[3] << 24) & _MASK
            event = body[4]
            n = body[5] | body[6] << 8
            if ticks.diff(t_ev, t_now) <= 0:  # it fired in the sleep: its IRQ runs now, at
                self._read_into(body, n)  # its own time (the older pending ones are later)
                self._fire_now(t_ev, event, n)
                continue
            k = self._pend_n
            if k >= _PENDING_MAX:  # more than the stack holds: lost, as on a full queue
                self._read_into(body, n)
                continue
            self._pend_t[k] = t_ev
            self._pend_ev[k] = event
            self._pend_len[k] = n
            if n <= _EV_SLOT:
                slot = self._slot_next  # round robin: a slot's last event was delivered
                self._slot_next = (slot + 1) % _PENDING_MAX
                self._pend_slot[k] = slot
                self._read_into(self._slots[slot], n)
            else:
                self._read_into(body, n)
                self._pend[k] = bytes(body[:n])
            self._pend_n = k + 1
        self._read_into(body, 2)
        n_rx = body[0] | body[1] << 8
        if self._in_pos >= self._in_len:
            self._in_pos = self._in_len = 0
        room_in = len(self._in) - self._in_len
        take = n_rx if n_rx <= room_in else room_in
        if take:
            self._read_into(memoryview(self._in)[self._in_len:], take)
        self._in_len += take
        if n_rx > take:  # the room sent with the sync is all the rig may send
            raise SystemExit("emulator link: %d USB bytes for %d of room" % (n_rx, take))
        self._base = self._mono = t_now
        self._excluded = self._charged = 0
        self._depth = 0  # a span an exception left open ends here
        if self._cpu is not None:
            self._cpu0 = self._cpu.us()
            self._pins0 = self.pin_calls
            self._spans0 = self.spans
            self._plan()

    def _read_into(self, buf, n):
        # a blocking readinto reads until it has n bytes, or the pipe's end
        if n and self._rx.readinto(buf, n) != n:
            if self._cpu is not None:
                print("EMU host stalls left out: %d, %d ms" % self._cpu.stalls())
                print("EMU gaps between looks at the clock (<4 us, <8 ... <1024, more): %s"
                      % " ".join(str(n) for n in self._cpu.gaps()))
            raise SystemExit(0)  # the emulator powered the board off
