"""The device application: wiring and the fixed-rate control loop.

Every control period (default 100 Hz) `step` reads as sense -> decide -> act -> report:
  1. sense: a bounded slice of host-link bytes, the EMG payloads the BLE IRQ queued
     (features -> intent per frame), the load cell when a conversion is ready, the
     encoder, the button;
  2. decide: the mode turns intent, button or host target into a tendon target; safety
     observes everything and vetoes; in the safe state core.release drives the hand free;
  3. act: the motor duty and the clutch, before anything that could take time or fail;
  4. report: fault transitions to the event log's RAM queue and the LED.
After the step the loop feeds the hardware watchdog, and writes at most a few log lines.
The loop never dies on an exception: `fail` commands the release first, with nothing
that can raise, then records. If the loop itself ends, the clutch is opened; if it hangs,
the watchdog resets the board, which opens the clutch through reset.
"""
import gc
import struct
import sys
from array import array

from micropython import const

from core import (
    atomic,
    config,
    donning,
    faults,
    features,
    intent,
    link,
    myo,
    release,
    status,
    ticks,
    unload,
)
from core.clock import AGE_MAX, Clock, age
from core.homing import Homing
from core.log import SECURITY_FILE, EventLog
from core.ringbuf import SLOT, PayloadRing
from core.safety import Safety
from core.telemetry import Telemetry
from core.tendon import Tendon

MODE_EMG = const(0)
MODE_BUTTON = const(1)
MODE_HOST = const(2)
MODE_MONITOR = const(3)  # classify and report; the tendon is never retracted
MODE_MAINTENANCE = const(4)  # the button held at power-on: provisioning, flashing; inert
MODES = {"emg": MODE_EMG, "button": MODE_BUTTON, "host": MODE_HOST, "monitor": MODE_MONITOR}
LED_FOR_MODE = (status.EMG, status.BUTTON, status.HOST, status.MONITOR, status.MAINTENANCE)

GC_EVERY = const(100)  # control periods between collections: short, bounded pauses
HEAP_STATS_MIN = const(5)  # collections between readings of the heap's figures: this many
HEAP_STATS_SPREAD = const(10)  # ... and up to this many more, pseudo-random (mean 9.5)
GC_LONG_PERIODS = const(3)  # a collecting period longer than this many periods is counted
HEALTH_EVERY = const(60000)  # periods between HEALTH records (10 min at 100 Hz)
RX_BUDGET = const(256)  # host-link bytes taken per period (the rest waits in the port)
LOG_LINES_PER_STEP = const(2)  # flash appends per period after the motor was commanded
LOG_HOLD_LINES = const(24)  # lines that wait for the motor to stop (half the log's queue)
FULL = const(1000)  # tendon targets are permille of the stroke: fully retracted
BOOTS_FILE = "boots"
SECLOG_MAX = const(16384)


class App:
    def __init__(self, board, cfg=None):
        self.board = board
        self.clock = Clock(board.ticks_us())
        cfg_error = None
        if cfg is None:
            cfg, cfg_error = config.load(board.ROOT)
        self.cfg = cfg
        self.boot, boot_error = _count_boot(board.ROOT)
        self.log = EventLog(board, cfg["log_max_bytes"], self.clock, self.boot)
        # its own file and a 10 s rate limit: a flood of strangers cannot crowd it out or
        # fill the flash (both logs rotate at their size)
        self.seclog = EventLog(board, SECLOG_MAX, self.clock, self.boot, 10000, SECURITY_FILE,
                               False)
        self.info = 0  # non-safety faults seen (sticky, for telemetry)
        self.safety = Safety(cfg, board.COUNTS_PER_MM)
        if cfg_error:
            self.safety.latch(faults.CONFIG)
            self.log.event("E", "CONFIG", "%s: no actuation until the clinic writes a valid "
                           "config and the device restarts" % cfg_error)
        if boot_error:
            self.log.event("W", "BOOT", "boot count not saved: %s" % boot_error)
        self._hz = cfg["control_hz"]  # fixed at boot, like the period and the PID's dt
        self.period = 1000000 // self._hz
        self.tendon = Tendon(
            board.COUNTS_PER_MM, cfg["stroke_mm"], cfg["control_hz"],
            cfg["kp"], cfg["ki"], cfg["kd"],
        )
        self.release = release.Release(cfg, board.COUNTS_PER_MM)
        self.homing = Homing(cfg, board.COUNTS_PER_MM)
        self._home_pending = bool(cfg["home_at_boot"])
        self._rehome = False
        self.calib = None  # boot-time stroke calibration, while it runs (core.calibrate)
        if cfg["calibrate_at_boot"] and cfg["actuate"] and not cfg_error:
            from core.calibrate import Calibration

            self.calib = Calibration(cfg)
        self._calib_goal = int(cfg["calib_max_mm"] * board.COUNTS_PER_MM)  # counts
        self.ring = PayloadRing(64)
        self._slot = bytearray(SLOT)
        self._raw_view = memoryview(self._slot)[:myo.RAW_LEN]
        self._s1 = array("l", [0] * myo.CHANNELS)
        self._s2 = array("l", [0] * myo.CHANNELS)
        self.emg_mode = cfg["emg_mode"]
        # features before a model is loaded (telemetry only): the paper's; the package's
        # spec replaces them, with the donning calibration its map (core.donning)
        raw = self.emg_mode == myo.EMG_RAW
        self.envelope = features.RawEnvelope(cfg["envelope_window"]) if raw else (
            features.FrameValues())
        self.cmap = None
        self.donning = None
        self.bad_payloads = 0
        self.frames = 0
        self._last_frame = None  # ring tick of the newest frame, during one step
        self._emg_age = AGE_MAX  # us since the newest frame
        self.intent = None
        self.model = None
        self.manifest = None
        self.mode = MODES.get(cfg["mode"], MODE_BUTTON)
        self.armed = False
        self.auth = link.Auth(board.ROOT)  # the device key: it also checks the package
        self.auth.log = self.seclog
        self._load_model()
        if self.mode == MODE_EMG and self.intent is None:
            self.mode = MODE_BUTTON
        self.tel = Telemetry(board.COUNTS_PER_MM, cfg["loadcell_counts_per_n"])
        self.usb = link.Link("usb", board.serial_write, self.auth, self._on_message, True)
        self.log.tap = self._log_to_host
        self._rx = bytearray(64)
        self._raw_msg = bytearray(20)
        self.myo = None
        self.ble_server = None
        self.ble = None
        self.duty = 0
        atomic.before_write = self._stop_for_flash  # the motor stops for them
        self.clutch = False  # engaged: the motor holds the spool (board starts it open)
        self.override = False  # button held in EMG mode
        self.host_share = 0  # host-commanded target, permille of the stroke
        self.host_at = None  # a scheduled host target: (tick, target) in host_at/host_next
        self.host_next = 0
        self.lease = 0  # us since the host last renewed its command
        self._lease_over = False
        self._button = False
        self._button_raw = False
        self._x_prev = 0  # encoder counts from home, last period
        self._active_prev = 0
        self._tare = []
        self.offset = 0
        self.counts_per_n = cfg["loadcell_counts_per_n"]
        self.heap_peak = 0  # live data after a collection (of those that read it)
        self.heap_hw = 0  # allocated (live and garbage) just before one (the same)
        self.heap_live = 0  # live data after the latest collection that read it
        self._collections = 0
        self._heap_at = 0  # the collection to read the heap's figures around
        self._spread = 0xACE1  # xorshift state: which collections those are
        self._gc_step = 0  # the step of the latest collection
        self.steps = 0
        self.overruns = 0
        # a period's work (step, log, ...) on the board's own clock, its collection aside:
        # the two have their own bounds, and one must not hide in the other's
        self.worst_us = 0
        self.worst_gc_us = 0  # longest collection (housekeeping())
        self.long_gcs = 0  # collecting periods longer than GC_LONG_PERIODS periods
        self._gc_late = -1  # periods a due collection has waited (-1: none due)
        self.slow_steps = 0  # periods whose work outlasted the period (collections aside)
        self.started = False
        self.repl_requested = False  # maintenance: leave the loop for the REPL (service)
        self.log.flush()  # boot is not time-critical: what it found is on record now
        self.seclog.flush()

    # setup -------------------------------------------------------------------------

    def _note(self, code, text):
        self.info |= code
        self.log.event("W", faults.name(code), text, quiet=True)

    def _load_model(self):
        # core.modelpkg (package checks, ~10 KB of bytecode) only runs here, once at boot:
        # imported for the load and dropped after it, unless something else had it loaded
        fresh = "core.modelpkg" not in sys.modules and "core.featspec" not in sys.modules
        try:
            from core import modelpkg

            score, manifest = modelpkg.load(self.board.ROOT, self.emg_mode, self.auth.hmac,
                                            device_id=self.board.DEVICE_ID.hex())
            cfg = self.cfg
            l_open = manifest.get("l_open", cfg["l_open"])
            l_close = manifest.get("l_close", cfg["l_close"])
            window_s = manifest.get("median_window_s", cfg["median_window_s"])
            window = intent.window_frames(window_s, 50)
            clf = intent.Classifier(score, manifest["open_index"])
            self.intent = intent.Intent(clf, window, l_open, l_close)
            self.model = manifest.get("model_id", "?")
            self.envelope = manifest.pop("extractor")
            self.cmap, self.donning, text = donning.at_boot(cfg, manifest)
            if text:
                self.log.event("I", "DONNING", text)
            # what MODEL_INFO reports, not the whole manifest (file list, self-test rows)
            self.manifest = {k: manifest.get(k) for k in link.MODEL_INFO_KEYS}
            self.log.event("I", "MODEL", "loaded %s L_O=%d L_C=%d window=%d" % (
                self.model, l_open, l_close, window))
            self.seclog.event("I", "PACKAGE", "accepted %s" % self.model)
        except Exception as e:  # ModelError, or a manifest with wrong types
            self._drop_model("model refused: %s; button only" % e)
        if fresh:
            unload("core.modelpkg")
            unload("core.featspec")  # the feature spec check, done

    def _drop_model(self, why):
        self.seclog.event("W", "PACKAGE", why)
        self.intent = None
        if self.mode == MODE_EMG:
            self.mode = MODE_BUTTON
            self.armed = False
        self._note(faults.MODEL, why)

    def start(self):
        board = self.board
        board.motor(0)
        board.clutch(False)
        board.led(status.BOOT)
        self.tendon.zero_here(board.encoder())
        if not self._home_pending and not self.safety.active & faults.CONFIG:
            self.clutch = True  # no homing asked for: the spool is held where it is
        if board.button():  # physical presence at power-on: maintenance, nothing moves
            self.mode = MODE_MAINTENANCE
            self.clutch = False
            self._home_pending = False
            self.seclog.event("W", "MAINTENANCE", "entered: button held at power-on")
            self.log.event("W", "MAINTENANCE", "entered: button held at power-on; restart "
                           "to leave")
        if board.reset_cause() == "watchdog":
            self.info |= faults.WATCHDOG
            self.log.event("E", "WATCHDOG", "the last run ended in a watchdog reset")
        self.log.event("I", "BOOT", "mode=%d emg_mode=%d stroke=%s" % (
            self.mode, self.emg_mode, self.cfg["stroke_mm"]))
        if self.calib is not None:
            self.log.event("I", "CALIBRATE", "at boot: %d permille up to %s N or %s mm" % (
                self.calib.duty, self.calib.force_n, self.calib.max_mm))
        if self.myo is not None:  # already attached (tests drive the EMG themselves)
            return
        try:
            from drivers.myo_central import MyoCentral

            bt, ble = board.ble()
            addr = self.cfg["myo_address"]
            self.myo = MyoCentral(bt, ble, self.emg_mode, self._on_notify, board.ticks_us,
                                  self._myo_log,
                                  bytes.fromhex(addr) if addr else None,
                                  on_address=self._remember_myo)
            ble.irq(self._ble_irq)
            self.myo.start()
        except Exception as e:
            self.myo = None
            self.log.event("E", "MYO", "EMG link not started: %r" % (e,))
            self.log.flush()
            return
        try:
            from drivers.ble_link import BleLink

            self.ble_server = BleLink(bt, ble, "orthosis-%s" % board.DEVICE_ID[-2:].hex(),
                                      self._myo_log)
            self.ble = link.Link("ble", self.ble_server.write, self.auth, self._on_message,
                                 False)
            self.ble_server.link = self.ble
        except Exception as e:
            self.ble_server = None
            self.log.event("E", "BLE", "host link over BLE not started: %r" % (e,))
        self.log.flush()

    def _ble_irq(self, event, data):
        """One radio, two roles: the host-link server's events, else the Myo central's."""
        server = self.ble_server
        if server is not None and server.irq(event, data):
            return
        central = self.myo
        if central is not None:
            central.irq(event, data)

    def _remember_myo(self, addr):
        """The armband a scan found streams: connect to it directly from now on."""
        text = addr.hex()
        if text == self.cfg["myo_address"]:
            return
        self.cfg["myo_address"] = text
        try:
            config.save(self.board.ROOT, {"myo_address": text})
            self.log.event("I", "MYO", "armband %s remembered" % text)
        except (OSError, ValueError) as e:
            self.log.event("E", "MYO", "armband %s not saved: %r" % (text, e))

    def _myo_log(self, code, text):
        # a stranger's BLE connects and disconnects come in floods: rate-limited
        self.log.event("I", code, text, quiet=code == "BLE" and text.startswith("host "))

    def _log_to_host(self, line):
        self.usb.send(link.LOG_LINE, line.encode())

    def _on_message(self, ln, typ, body, start, end):
        from core import service  # imported at the first host message, not at boot

        service.handle(self, ln, typ, body, start, end)

    def set_mode(self, mode):
        if mode != self.mode:
            self.mode = mode
            self.armed = False
            self.override = False
            self.host_share = 0
            self.host_at = None
            self.log.event("I", "MODE", "mode %d" % mode)
            self._led(LED_FOR_MODE[mode])

    def renew_lease(self):
        """An authenticated host message arrived: its command stands for host_lease_ms."""
        self.lease = 0
        self._lease_over = False

    def _poll_link(self):
        rx = self._rx
        taken = 0
        while taken < RX_BUDGET:  # a host that floods the port cannot stretch the step
            n = self.board.serial_read(rx)
            if n <= 0:
                return
            self.usb.feed(rx, n)
            taken += n

    # IRQ context: copy bytes, nothing else ------------------------------------------

    def _on_notify(self, char, data):
        self.ring.put(char, data, self.board.ticks_us())

    # control task --------------------------------------------------------------------

    # heap-locked in tests/mp/alloc_cases.py (payloads that decode: a bad one is logged)
    def _drain(self):
        ring = self.ring
        slot = self._slot
        if ring.dropped:
            self._note(faults.RING_OVERFLOW, "%d payloads dropped" % ring.dropped)
            ring.dropped = 0
        while True:
            n = ring.get(slot)
            if n < 0:
                return
            t = ring.t
            raw = self.emg_mode == myo.EMG_RAW
            if raw:
                err = myo.decode_raw(slot, n, self._s1, self._s2)
            else:
                err = myo.decode_filtered(slot, n, self._s1)
            if err:
                self.bad_payloads += 1
                self._note(faults.BAD_PAYLOAD, "char %d: %d bytes (%s), dropped" % (
                    ring.char, n, "truncated" if err == myo.TRUNCATED else "oversize"))
                continue
            self._last_frame = t
            if not raw:
                self._sample(self._s1, t)
                continue
            if self.cfg["stream_raw"]:
                struct.pack_into("<I", self._raw_msg, 0, t)
                self._raw_msg[4:20] = self._raw_view
                self.usb.send(link.RAW_EMG, self._raw_msg)
            self._sample(self._s1, t)
            self._sample(self._s2, t)

    # heap-locked in tests/mp/alloc_cases.py (no calibration running: its cue logs)
    def _sample(self, x, t):
        """One raw sample (mode 0x01: one frame): donning calibration, then features."""
        d = self.donning
        if d is not None and d.feed(x, t):  # rest, open, close measured: map from now on
            self.cmap, level, text = d.finish(self.board.ROOT, self.cfg, self.model)
            self.donning = None
            unload("core.donning_run")  # the calibration's code, no longer needed
            self.envelope.reset()
            if self.intent is not None:
                self.intent.reset()
            self.log.event(level, "DONNING", text)
        elif d is not None and d.cue >= 0:
            self.log.event("I", "DONNING", donning.PHASE_NAMES[d.take_cue()])
            if self.myo is not None:
                self.myo.cue()
        cm = self.cmap
        if cm is not None:
            x = cm.apply(x)
        if self.envelope.push(x):
            self._frame(self.envelope.frame, t)

    # heap-locked in tests/mp/alloc_cases.py (a permille backend: compact forest, native)
    def _frame(self, psi, t):
        self.frames += 1
        self.safety.frames(1)
        it = self.intent
        p = p2 = cmd = 0
        if it is not None and self.donning is None:  # no control while it calibrates
            try:
                it.step(psi)
                p, p2, cmd = it.p_open, it.p_open2, it.command
            except Exception as e:  # the model itself is broken: stop trusting it
                self._drop_model("model failed at run time: %r; button only" % (e,))
        rec = self.tel.pack(
            t, self.frames, p, p2, cmd, self.mode, self.safety.active | self.info,
            self.tendon.x, self.safety.force, self.duty,
            self.auth.rejected, self.usb.decoder.bad, psi,
        )
        wire = self.usb.send(link.TELEMETRY, rec)  # the board queues it; never blocks
        server = self.ble_server
        ble = self.ble
        if server is not None and server.secure and ble is not None and ble.authed:
            server.write(wire)  # the same frame: encoded once

    # heap-locked in tests/mp/alloc_cases.py (with the tare done)
    def _read_loadcell(self):
        cell = self.board.loadcell
        if not cell.ready():
            return
        raw = cell.read()
        tare = self._tare
        if (self.homing.running or self._home_pending) and len(tare) < self.cfg["tare_samples"]:
            return  # boot: the tendon may still be under tension: no tare, no force yet
        if len(tare) < self.cfg["tare_samples"]:
            if isinstance(raw, int):
                tare.append(raw)
                if len(tare) == self.cfg["tare_samples"]:
                    self.offset = sum(tare) // len(tare)
                    if min(tare) == max(tare):  # a live HX711 is never this quiet
                        self.safety.tare_suspect()
                    self.log.event("I", "TARE", "offset=%d" % self.offset)
            return
        self.safety.loadcell_sample(raw, self.offset)

    # heap-locked in tests/mp/alloc_cases.py
    def _read_button(self):
        raw = bool(self.board.button())
        if raw == self._button_raw:  # two equal reads a period apart: debounced
            self._button = raw
        self._button_raw = raw
        return self._button

    # heap-locked in tests/mp/alloc_cases.py (button and EMG modes)
    def _target(self, button, dt):
        """Tendon target (permille of the stroke) the mode asks for, before safety."""
        mode = self.mode
        if mode == MODE_BUTTON:
            return FULL if button else 0
        if mode == MODE_HOST:
            self.lease = age(self.lease, dt)
            if self.lease > self.cfg["host_lease_ms"] * 1000:
                if not self._lease_over:  # the host went quiet: its command lapses
                    self._lease_over = True
                    self.host_share = 0
                    self.host_at = None
                    self.log.event("W", "HOST", "lease expired: tendon released")
                return 0
            at = self.host_at
            if at is not None and ticks.diff(self.board.ticks_us(), at) >= 0:
                self.host_share = self.host_next
                self.host_at = None
            return self.host_share
        if mode == MODE_MONITOR:
            return 0
        it = self.intent
        if it is None:
            return 0
        if button:
            self.override = True
            return FULL
        if self.override:  # released: tendon goes at once; EMG must say CLOSE first
            if it.command == intent.CLOSE:
                self.override = False
            return 0
        return FULL if it.command == intent.OPEN else 0

    # heap-locked in tests/mp/alloc_cases.py
    def _allows(self, button, target):
        """After a fault, resume only once the user's intent no longer asks to open."""
        if self.mode == MODE_BUTTON:
            return not button
        if self.mode == MODE_HOST or self.mode == MODE_MONITOR:
            return target == 0
        it = self.intent
        return it is not None and it.filter.full() and it.command == intent.CLOSE and not button

    # heap-locked in tests/mp/alloc_cases.py (button and EMG modes, steady state)
    def step(self, now):
        dt = self.clock.update(now)
        # sense
        self._poll_link()
        if self.myo is not None:
            self.myo.poll(now)
        if self.ble_server is not None:
            self.ble_server.poll()
        self._last_frame = None
        self._drain()
        self._emg_age = age(self._emg_age, dt)
        if self._last_frame is not None:
            d = ticks.diff(now, self._last_frame)
            self._emg_age = d if d > 0 else 0
        self._read_loadcell()
        counts = self.board.encoder()
        x = self.tendon.measure(counts)
        dx = x - self._x_prev
        self._x_prev = x
        held = self._read_button()
        # a press held past button_max_ms is ignored until it lets go (BUTTON_STUCK)
        button = held and not self.safety.active & faults.BUTTON_STUCK
        # decide
        target = self._target(button, dt)
        streaming = self.myo is not None and self.myo.streaming()
        emg_needed = self.mode == MODE_EMG and not button and self.calib is None
        # the error safety watches for a stall: to the tendon's target, or while calibrating
        # to where the calibration pulls (else a stuck count at home would look like
        # "there" and no stall, no encoder fault could fire)
        cal = self.calib
        goal = self.tendon.target if cal is None else self._calib_goal
        active = self.safety.check(
            dt, 0 if self.homing.running else self.duty, dx, goal - x, x,
            self._emg_age if streaming else None, emg_needed, held)
        new_safe = active & faults.SAFE_MASK & ~self._active_prev
        if new_safe:  # a new reason to be safe: the release starts (again) now
            self.release.restart()
            self.armed = False
        duty = self._decide(dt, counts, x, button, target, active)
        # act
        self.board.motor(duty)
        self.duty = duty
        self._set_clutch()
        # report
        self._faults_changed(active, now)

    # heap-locked in tests/mp/alloc_cases.py (armed, or the safe state)
    def _decide(self, dt, counts, x, button, target, active):
        if active & faults.CONFIG or self.mode == MODE_MAINTENANCE:
            return 0  # unconfigured, or in maintenance: clutch open, the motor never driven
        if (self._home_pending or self.homing.running) and not active & faults.LATCHED:
            return self._home(dt, counts, x)  # extending: allowed in the safe state too
        if self.calib is not None:  # it ends itself on a fault, then the release runs
            return self._calibrate(self.calib, x, button)
        if self.safety.safe():
            self.armed = False
            return self._release(dt, x, active)
        if self._rehome:  # the clutch was opened: find home again before anything moves
            self._rehome = False
            self._home_pending = True
            return self._home(dt, counts, x)
        if not self.armed:
            self.armed = self._allows(button, target)
            if self.armed:
                self.log.event("I", "ARMED", "resuming mode %d" % self.mode)
        self.tendon.set_share(target if self.armed and self.cfg["actuate"] else 0)
        return self.tendon.step(self.safety.max_duty())

    # heap-locked in tests/mp/alloc_cases.py
    def _release(self, dt, x, active):
        """Safe state: core.release; a release not confirmed in time, or any latched
        fault once it ran, leaves the clutch open (homing again before any actuation)."""
        r = self.release
        duty = r.step(dt, x, not active & faults.ENCODER, self.safety.force,
                      self.safety.force_trusted())
        if r.state == release.DROPPED or (r.state == release.RELEASED and
                                          active & faults.LATCHED):
            self._open_clutch()
        self.tendon.set_share(0)
        self.tendon.pid.reset(x)
        return duty

    def _open_clutch(self):
        if self.clutch:
            self.clutch = False
            self._rehome = True  # the encoder no longer knows where the spool is

    # heap-locked in tests/mp/alloc_cases.py
    def _set_clutch(self):
        board = self.board
        board.clutch(self.clutch)

    def _home(self, dt, counts, x):
        h = self.homing
        if self._home_pending:
            self._home_pending = False
            self.clutch = True
            self._set_clutch()
            h.begin(counts)
        duty = h.step(dt, counts)
        if h.running:
            return duty
        if h.reversed:
            self.safety.latch(faults.ENCODER)
            self.log.event("E", "HOME", "encoder counts up while extending: reversed")
            return 0
        self.tendon.zero_here(counts)
        self._x_prev = 0
        if h.late:
            self.log.event("W", "HOME", "no end stop within %d ms; zeroed where it is" %
                           self.cfg["home_timeout_ms"])
        else:
            self.log.event("I", "HOME", "extended end stop found %.1f mm out" %
                           (h.travel / self.board.COUNTS_PER_MM))
        return 0

    def _calibrate(self, cal, x, button):
        """Boot-time stroke calibration drives the motor until it ends; then the mode
        path (not armed yet: target 0) releases the tendon home. It works in mm and N (once
        per hand, at boot: the floats it makes are not a steady-state cost)."""
        duty = cal.step(self.clock.t, x / self.board.COUNTS_PER_MM,
                        self.safety.force / self.counts_per_n,
                        len(self._tare) >= self.cfg["tare_samples"], self.safety.safe(),
                        button, self.safety.max_duty())
        if cal.running():
            return duty
        self.calib = None
        self.tendon.pid.reset(x)
        level, text = cal.finish(self.board.ROOT, self.cfg, faults.names(self.safety.active))
        self.tendon.set_stroke(self.cfg["stroke_mm"])
        self.safety.set_stroke(self.cfg["stroke_mm"])
        self.log.event(level, "CALIBRATE", text)
        return 0

    # heap-locked in tests/mp/alloc_cases.py (when nothing changed: else it logs)
    def _faults_changed(self, active, now):
        prev = self._active_prev
        if active == prev:
            return
        self._active_prev = active  # first: a failing LED below must not replay this
        for bit, label in faults.NAMES:
            if active & bit and not prev & bit:
                self.log.event("E", "FAULT", label, now)
            elif prev & bit and not active & bit:
                self.log.event("I", "CLEAR", label, now)
        if active & faults.SAFE_MASK and not prev & faults.SAFE_MASK:
            if self.intent is not None:
                self.intent.reset()
            self._led(status.SAFE)
        elif prev & faults.SAFE_MASK and not active & faults.SAFE_MASK:
            self._led(LED_FOR_MODE[self.mode])

    def _led(self, state):
        try:
            self.board.led(state)
        except Exception:  # a dead status LED is no reason to stop controlling
            pass

    def fail(self, e):
        """An exception escaped a step. The release comes first, built only from board
        calls and integers; if even that raises, motor off and clutch open. Only then is
        the exception recorded, and the log never raises."""
        board = self.board
        try:
            s = self.safety
            if not s.safe():
                self.release.restart()
            s.exception()
            self.armed = False
            duty = self.release.step(self.clock.dt, 0, False, s.force, s.force_trusted())
            board.motor(duty)
            self.duty = duty
            if self.release.state == release.DROPPED:
                self._open_clutch()
            board.clutch(self.clutch)
        except Exception:
            board.motor(0)
            board.clutch(False)
            self.duty = 0
            self.clutch = False
            self._rehome = True
        try:
            if not self._active_prev & faults.EXCEPTION:
                self._active_prev |= faults.EXCEPTION
                self.log.event("E", "FAULT", "EXCEPTION")
            self.log.event("E", "EXCEPTION", repr(e), quiet=True)
        except Exception:
            pass

    def _health(self):
        """A periodic record: a worn device's memory, timing and link, over days."""
        self.log.event("I", "HEALTH", "steps=%d frames=%d heap_live=%d heap_peak=%d "
                       "heap_hw=%d worst_us=%d worst_gc_us=%d slow=%d overruns=%d bad=%d "
                       "log_lost=%d gcs=%d long_gcs=%d" % (
                           self.steps, self.frames, self.heap_live, self.heap_peak,
                           self.heap_hw, self.worst_us, self.worst_gc_us, self.slow_steps,
                           self.overruns, self.bad_payloads, self.log.lost, self._collections,
                           self.long_gcs))

    def _flush_logs(self):
        """Flash appends stall the CPU on the ESP32-S3 (milliseconds, a sector erase up to
        400 ms at the datasheet's maximum) while the PWM keeps its duty, unwatched: never
        with the motor driven. The lines go to the console and the link at once and wait
        for the flash while it is; once half the queue waits, the motor stops for them
        (the gearbox holds the tendon; the next step drives again). Returns the lines
        written to flash."""
        if self.log.pending() + self.seclog.pending() >= LOG_HOLD_LINES:
            self._stop_for_flash()
        flash = not self.duty
        return self.log.flush(LOG_LINES_PER_STEP, flash) + self.seclog.flush(1, flash)

    def _stop_for_flash(self):
        """Before a flash write (these lines; core.atomic's files: config, key, counters,
        written from the step too): the motor stops; the next step drives again."""
        if self.duty:
            self.board.motor(0)
            self.duty = 0

    def housekeeping(self):
        """Collects garbage. Returns the time it took (us, the board's clock)."""
        t0 = self.board.ticks_us()
        gc.collect()
        self._collections += 1
        self._gc_step = self.steps
        took = ticks.diff(self.board.ticks_us(), t0)
        if took > self.worst_gc_us:
            self.worst_gc_us = took
        return took

    def _read_heap(self, before):
        """The heap's allocated bytes just before a collection (heap_hw) or just after
        (heap_live, heap_peak)."""
        used = gc.mem_alloc() if hasattr(gc, "mem_alloc") else 0  # CPython: no such figure
        if before:
            if used > self.heap_hw:
                self.heap_hw = used
        else:
            self.heap_live = used
            if used > self.heap_peak:
                self.heap_peak = used

    def _heap_figures(self):
        """gc.mem_alloc walks the whole allocation table, more than a sweep does: read
        beside every collection, the two made its period 7 ms longer on the ESP32-S3 by the
        cost model. So they are read around the loop's first collection and then one in
        HEAP_STATS_MIN to HEAP_STATS_MIN + HEAP_STATS_SPREAD - 1, pseudo-random (a heap
        that peaks in step with a fixed stride would never be seen), each in a period of
        its own: the one before (heap_hw), and the second after (heap_live: the first
        handles the radio events that queued during the collection)."""
        n = self._collections
        # >=: a collection that waited 98 periods for the flash has the next one due at
        # once, and its second period after never comes (REVIEW helper-26)
        if n >= self._heap_at and self.steps - self._gc_step >= 2:
            self._read_heap(False)
            x = self._spread  # xorshift16 (7, 9, 8)
            x ^= (x << 7) & 0xFFFF
            x ^= x >> 9
            x ^= (x << 8) & 0xFFFF
            self._spread = x
            self._heap_at = n + HEAP_STATS_MIN + x % HEAP_STATS_SPREAD
        elif n == self._heap_at - 1 and self.steps % GC_EVERY == GC_EVERY - 1:
            # once: the collection is due at the next period, and this runs in none of
            # the periods it may wait for the flash
            self._read_heap(True)

    def run(self, until=None):
        """The scheduler: control steps at a fixed rate on the board's clock."""
        board = self.board
        if not self.started:
            self.start()
            self.started = True
            if self.mode != MODE_MAINTENANCE:  # inert there, and mpremote may take over
                board.wdt_start(self.cfg["watchdog_ms"])
        self.log.flush(flash=not self.duty)
        self._read_heap(True)
        self.housekeeping()
        self._read_heap(False)
        self._heap_at = self._collections + 1  # the loop's first
        nxt = board.ticks_us()
        try:
            while (until is None or self.steps < until) and not self.repl_requested:
                now = board.ticks_us()
                late = ticks.diff(now, nxt)
                if late >= 0:
                    if late >= self.period:  # missed a period: count it, do not catch up
                        self.overruns += 1
                        self.info |= faults.OVERRUN
                        nxt = now
                    try:
                        self.step(now)
                    except Exception as e:
                        self.fail(e)
                    board.wdt_feed()  # a step, or its fault path, completed
                    self.steps += 1
                    wrote = self._flush_logs()
                    if self.steps % GC_EVERY == 0 and self._gc_late < 0:
                        self._gc_late = 0  # due; late while it waits
                    # a collection never shares a period with a flash write (an erase alone
                    # is 45 ms), unless it has waited GC_EVERY periods for one without
                    collected = 0
                    if self._gc_late >= 0 and (not wrote or self._gc_late >= GC_EVERY):
                        self._gc_late = -1
                        collected = self.housekeeping()
                    elif self._gc_late >= 0:
                        self._gc_late += 1
                    else:
                        self._heap_figures()
                    if self.steps % HEALTH_EVERY == 0:
                        self._health()
                    took = ticks.diff(board.ticks_us(), now)  # all of this period's work
                    if collected and took > GC_LONG_PERIODS * self.period:
                        self.long_gcs += 1
                    took -= collected
                    if took > self.worst_us:
                        self.worst_us = took
                    if took > self.period:
                        self.slow_steps += 1
                        self.log.event("W", "OVERRUN", "step %d took %d us" % (self.steps, took),
                                       quiet=True)
                    nxt = ticks.add(nxt, self.period)
                board.sleep_until(nxt)
        except BaseException:  # power-off, Ctrl-C, a dying loop: free the hand
            board.motor(0)
            board.clutch(False)
            self.duty = 0
            raise
        finally:
            self.log.event("I", "STOP", "steps=%d frames=%d heap_peak=%d heap_hw=%d bad=%d "
                           "overruns=%d slow=%d worst_us=%d worst_gc_us=%d log_lost=%d gcs=%d "
                           "long_gcs=%d" % (
                               self.steps, self.frames, self.heap_peak, self.heap_hw,
                               self.bad_payloads, self.overruns, self.slow_steps,
                               self.worst_us, self.worst_gc_us, self.log.lost,
                               self._collections, self.long_gcs))
            flash = not self.duty  # run(until=...) may end with the motor driven
            self.log.flush(flash=flash)
            self.seclog.flush(flash=flash)
        if self.repl_requested:
            board.repl()


def _count_boot(root):
    """This boot's number (1 for the first), kept on flash. Returns (boot, error)."""
    path = config._join(root, BOOTS_FILE)
    n = 0
    try:
        with open(path) as f:
            n = int(f.read())
    except (OSError, ValueError):
        pass
    n += 1
    try:
        atomic.write(path, b"%d" % n)
    except OSError as e:
        return n, repr(e)
    return n, None


def run(board):
    App(board).run()
