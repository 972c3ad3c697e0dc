"""The device application: wiring and the fixed-rate control loop.

Every control period (default 100 Hz):
  1. decode the EMG payloads the BLE IRQ queued, run features -> intent per frame;
  2. read the load cell when a conversion is ready, read the encoder;
  3. the mode turns intent, button or host target into a tendon target;
  4. safety observes everything and vetoes: in the safe state the tendon is released
     (never retracted) for at most `release_ms`, then the motor is off;
  5. PID -> motor duty.
The loop never dies on an exception: it records it, goes safe and carries on.
"""
import gc
import struct
import sys
from array import array

from micropython import const

from core import config, donning, faults, features, intent, link, myo, status, ticks
from core.log import EventLog
from core.ringbuf import SLOT, PayloadRing
from core.safety import Safety
from core.telemetry import Telemetry
from core.tendon import Tendon

MODE_EMG = const(0)
MODE_BUTTON = const(1)
MODE_HOST = const(2)
MODES = {"emg": MODE_EMG, "button": MODE_BUTTON, "host": MODE_HOST}
LED_FOR_MODE = (status.EMG, status.BUTTON, status.HOST)

GC_EVERY = const(100)  # control periods between collections: short, bounded pauses


class App:
    def __init__(self, board, cfg=None):
        self.board = board
        if cfg is None:
            cfg, cfg_error = config.load(board.ROOT)
        else:
            cfg_error = None
        self.cfg = cfg
        self.log = EventLog(board, cfg["log_max_bytes"])
        self.info = 0  # non-safety faults seen (sticky, for telemetry)
        if cfg_error:
            self._note(faults.CONFIG, cfg_error)
        self._hz = cfg["control_hz"]  # fixed at boot, like the period and the PID's dt
        self.period = 1000000 // self._hz
        self.safety = Safety(cfg)
        self.tendon = Tendon(
            board.COUNTS_PER_MM, cfg["stroke_mm"], cfg["control_hz"],
            cfg["kp"], cfg["ki"], cfg["kd"],
        )
        # The encoder counts from wherever the tendon was at power-on: after a power cut
        # with the hand held open that is not home. Homing drives the tendon out (the
        # release direction, never retraction) until it rests on the extended end stop,
        # and only then zeroes the encoder and tares the load cell on a slack tendon.
        self.homing = bool(cfg["home_at_boot"])
        self._home_counts = 0
        self._home_still = None
        self._home_start = None
        self.calib = None  # boot-time stroke calibration, while it runs (core.calibrate)
        if cfg["calibrate_at_boot"] and cfg["actuate"]:
            from core.calibrate import Calibration

            self.calib = Calibration(cfg)
        self.ring = PayloadRing(64)
        self._slot = bytearray(SLOT)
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
        self._last_frame = None
        self.intent = None
        self.model = None
        self.manifest = None
        self.mode = MODES.get(cfg["mode"], MODE_BUTTON)
        self.armed = False
        self._load_model()
        if self.mode == MODE_EMG and self.intent is None:
            self.mode = MODE_BUTTON
        self.tel = Telemetry()
        self.auth = link.Auth(board.ROOT)
        self.usb = link.Link("usb", board.serial_write, self.auth, self._on_message, True)
        self.log.tap = self._log_to_host
        self._rx = bytearray(64)
        self._raw_msg = bytearray(20)
        self.myo = None
        self.ble_server = None
        self.ble = None
        self.duty = 0
        self.override = False  # button held in EMG mode
        self.host_fraction = 0.0
        self.host_at = None  # a scheduled host target: (tick, target) in host_at/host_next
        self.host_next = 0.0
        self._button = False
        self._button_raw = False
        self._x_prev = 0.0
        self._safe_since = None
        self._active_prev = 0
        self._tare = []
        self.offset = 0
        self.counts_per_n = cfg["loadcell_counts_per_n"]
        self.heap_peak = 0  # live data after a collection
        self.heap_hw = 0  # allocated (live and garbage) just before a collection
        self.steps = 0
        self.overruns = 0
        self.started = False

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

            score, manifest = modelpkg.load(self.board.ROOT, self.emg_mode)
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
        except Exception as e:  # ModelError, or a manifest with wrong types
            self._drop_model("model refused: %s; button only" % e)
        if fresh:
            _unload("core.modelpkg")
            _unload("core.featspec")  # the feature spec check, done

    def _drop_model(self, why):
        self.intent = None
        if self.mode == MODE_EMG:
            self.mode = MODE_BUTTON
            self.armed = False
        self._note(faults.MODEL, why)

    def start(self):
        self.board.motor(0)
        self.board.led(status.BOOT)
        self.tendon.zero_here(self.board.encoder())
        self.log.event("I", "BOOT", "mode=%d emg_mode=%d stroke=%s" % (
            self.mode, self.emg_mode, self.cfg["stroke_mm"]))
        if self.calib is not None:
            self.log.event("I", "CALIBRATE", "at boot: %d permille up to %s N or %s mm" % (
                self.calib.duty, self.calib.force_n, self.calib.max_mm))
        if self.myo is not None:  # already attached (tests drive the EMG themselves)
            return
        try:
            from drivers.myo_central import MyoCentral

            bt, ble = self.board.ble()
            addr = self.cfg["myo_address"]
            self.myo = MyoCentral(bt, ble, self.emg_mode, self._on_notify, self.board.ticks_us,
                                  self._myo_log,
                                  bytes.fromhex(addr) if addr else None,
                                  on_address=self._remember_myo)
            ble.irq(self._ble_irq)
            self.myo.start()
        except Exception as e:
            self.myo = None
            self.log.event("E", "MYO", "EMG link not started: %r" % (e,))
            return
        try:
            from drivers.ble_link import BleLink

            self.ble_server = BleLink(bt, ble, "orthosis-%s" % self.board.DEVICE_ID[-2:].hex(),
                                      self._myo_log)
            self.ble = link.Link("ble", self.ble_server.write, self.auth, self._on_message,
                                 False)
            self.ble_server.link = self.ble
        except Exception as e:
            self.ble_server = None
            self.log.event("E", "BLE", "host link over BLE not started: %r" % (e,))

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
        except OSError as e:
            self.log.event("E", "MYO", "armband %s not saved: %r" % (text, e))

    def _myo_log(self, code, text):
        self.log.event("I", code, text)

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
            self.host_fraction = 0.0
            self.host_at = None
            self.log.event("I", "MODE", "mode %d" % mode)
            self.board.led(LED_FOR_MODE[mode])

    def _poll_link(self):
        rx = self._rx
        while True:
            n = self.board.serial_read(rx)
            if n <= 0:
                return
            self.usb.feed(rx, n)

    # IRQ context: copy bytes, nothing else ------------------------------------------

    def _on_notify(self, char, data):
        self.ring.put(char, data, self.board.ticks_us())

    # control task --------------------------------------------------------------------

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
                self._raw_msg[4:20] = slot[:16]
                self.usb.send(link.RAW_EMG, self._raw_msg)
            self._sample(self._s1, t)
            self._sample(self._s2, t)

    def _sample(self, x, t):
        """One raw sample (mode 0x01: one frame): donning calibration, then features."""
        d = self.donning
        if d is not None and d.feed(x, t):  # rest, open, close measured: map from now on
            self.cmap, level, text = d.finish(self.board.ROOT, self.cfg, self.model)
            self.donning = None
            _unload("core.donning_run")  # the calibration's code, no longer needed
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

    def _frame(self, psi, t):
        self.frames += 1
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
        wire = self.usb.send(link.TELEMETRY, rec)
        server = self.ble_server
        if server is not None and server.secure:  # the same frame: encode it once
            server.write(wire)

    def _read_loadcell(self, now):
        cell = self.board.loadcell
        if not cell.ready():
            return
        raw = cell.read()
        if self.homing:
            return  # the tendon may still be under tension: no tare, no force yet
        if len(self._tare) < self.cfg["tare_samples"]:
            if isinstance(raw, int):
                self._tare.append(raw)
                if len(self._tare) == self.cfg["tare_samples"]:
                    self.offset = sum(self._tare) // len(self._tare)
                    self.log.event("I", "TARE", "offset=%d" % self.offset)
            return
        self.safety.loadcell_sample(raw, now, self.offset, self.counts_per_n)

    def _read_button(self):
        raw = bool(self.board.button())
        if raw == self._button_raw:  # two equal reads a period apart: debounced
            self._button = raw
        self._button_raw = raw
        return self._button

    def _target(self, button):
        """Tendon target (share of stroke) the mode asks for, before safety."""
        if self.mode == MODE_BUTTON:
            return 1.0 if button else 0.0
        if self.mode == MODE_HOST:
            at = self.host_at
            if at is not None and ticks.diff(self.board.ticks_us(), at) >= 0:
                self.host_fraction = self.host_next
                self.host_at = None
            return self.host_fraction
        it = self.intent
        if it is None:
            return 0.0
        if button:
            self.override = True
            return 1.0
        if self.override:  # released: tendon goes at once; EMG must say CLOSE first
            if it.command == intent.CLOSE:
                self.override = False
            return 0.0
        return 1.0 if it.command == intent.OPEN else 0.0

    def _allows(self, button, target):
        """After a fault, resume only once the user's intent no longer asks to open."""
        if self.mode == MODE_BUTTON:
            return not button
        if self.mode == MODE_HOST:
            return target == 0.0
        it = self.intent
        return it is not None and it.filter.full() and it.command == intent.CLOSE and not button

    def step(self, now):
        self._poll_link()
        if self.myo is not None:
            self.myo.poll(now)
        if self.ble_server is not None:
            self.ble_server.poll()
        self._drain()
        self._read_loadcell(now)
        counts = self.board.encoder()
        x = self.tendon.measure(counts)
        speed = (x - self._x_prev) * self._hz
        self._x_prev = x
        button = self._read_button()
        target = self._target(button)
        streaming = self.myo is not None and self.myo.streaming()
        emg_age = None
        if streaming and self._last_frame is not None:  # link down: no EMG, whatever came last
            emg_age = ticks.diff(now, self._last_frame)
        emg_needed = self.mode == MODE_EMG and not button and self.calib is None
        active = self.safety.check(  # homing drives into the end stop on purpose
            now, 0 if self.homing else self.duty, speed, self.tendon.target - x, emg_age,
            emg_needed)
        self._faults_changed(active, now)
        if self.homing:
            self.duty = self._home(now, counts, x)
        elif self.calib is not None:
            self.duty = self._calibrate(self.calib, now, x, button)
        elif self.safety.safe():
            self.armed = False
            self.duty = self._release(now)
        else:
            if not self.armed:
                self.armed = self._allows(button, target)
                if self.armed:
                    self.log.event("I", "ARMED", "resuming mode %d" % self.mode)
            self.tendon.set_fraction(target if self.armed and self.cfg["actuate"] else 0.0)
            self.duty = self.tendon.step(self.safety.max_duty())
        self.board.motor(self.duty)

    def _home(self, now, counts, x):
        """Extend until the encoder has not moved for home_still_ms (the end stop) or
        home_timeout_ms passed; then zero there and let the tare begin."""
        if self._home_start is None:
            self._home_start = now
            self._home_still = now
            self._home_counts = counts
        if abs(counts - self._home_counts) > 1:
            self._home_counts = counts
            self._home_still = now
        cfg = self.cfg
        still = ticks.diff(now, self._home_still) >= cfg["home_still_ms"] * 1000
        late = ticks.diff(now, self._home_start) >= cfg["home_timeout_ms"] * 1000
        if not (still or late):
            return -cfg["home_duty"]
        self.homing = False
        self.tendon.zero_here(counts)
        self._x_prev = 0.0
        if late:
            self.log.event("W", "HOME", "no end stop within %d ms; zeroed where it is" %
                           cfg["home_timeout_ms"], now)
        else:
            self.log.event("I", "HOME", "extended end stop found %.1f mm out" % -x, now)
        return 0

    def _calibrate(self, cal, now, x, button):
        """Boot-time stroke calibration drives the motor until it ends; then the mode
        path (not armed yet: target 0) releases the tendon home."""
        duty = cal.step(now, x, self.safety.force, len(self._tare) >= self.cfg["tare_samples"],
                        self.safety.safe(), button, self.safety.max_duty())
        if cal.running():
            return duty
        self.calib = None
        self.tendon.pid.reset(x)
        level, text = cal.finish(self.board.ROOT, self.cfg, faults.names(self.safety.active))
        self.tendon.stroke = self.cfg["stroke_mm"]
        self.log.event(level, "CALIBRATE", text, now)
        return 0

    def _release(self, now):
        """Safe state: extend towards home for at most release_ms, then motor off."""
        self.tendon.set_fraction(0.0)
        if ticks.diff(now, self._safe_since) > self.cfg["release_ms"] * 1000:
            self.tendon.pid.reset(self.tendon.x)
            return 0
        return self.tendon.step(0)  # max_duty 0: only ever extends

    def _faults_changed(self, active, now):
        prev = self._active_prev
        if active == prev:
            return
        for bit, label in faults.NAMES:
            if active & bit and not prev & bit:
                self.log.event("E", "FAULT", label, now)
            elif prev & bit and not active & bit:
                self.log.event("I", "CLEAR", label, now)
        if active & faults.SAFE_MASK and not prev & faults.SAFE_MASK:
            self._safe_since = now
            self.board.led(status.SAFE)
            if self.intent is not None:
                self.intent.reset()
        elif prev & faults.SAFE_MASK and not active & faults.SAFE_MASK:
            self.board.led(LED_FOR_MODE[self.mode])
        self._active_prev = active

    def fail(self, e, now):
        """An exception escaped a step: record it, go safe, keep running."""
        self.safety.exception(now)
        self.log.event("E", "EXCEPTION", repr(e), now)
        try:
            self._faults_changed(self.safety.active, now)
            self.duty = self._release(now)
        except Exception:
            self.duty = 0
        self.board.motor(self.duty)

    def housekeeping(self):
        before = gc.mem_alloc() if hasattr(gc, "mem_alloc") else 0
        if before > self.heap_hw:
            self.heap_hw = before
        gc.collect()
        used = gc.mem_alloc() if hasattr(gc, "mem_alloc") else 0  # CPython: no such figure
        if used > self.heap_peak:
            self.heap_peak = used

    def run(self, until=None):
        """The scheduler: control steps at a fixed rate on the board's clock."""
        board = self.board
        if not self.started:
            self.start()
            self.started = True
        self.housekeeping()
        nxt = board.ticks_us()
        try:
            while until is None or self.steps < until:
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
                        self.fail(e, now)
                    self.steps += 1
                    if self.steps % GC_EVERY == 0:
                        self.housekeeping()
                    nxt = ticks.add(nxt, self.period)
                board.sleep_until(nxt)
        except BaseException:  # power-off, Ctrl-C: leave the motor off
            board.motor(0)
            raise
        finally:
            self.log.event("I", "STOP", "steps=%d frames=%d heap_peak=%d heap_hw=%d bad=%d "
                           "overruns=%d" % (self.steps, self.frames, self.heap_peak,
                                            self.heap_hw, self.bad_payloads,
                                            self.overruns))


def _unload(name):
    """Forget a module imported for one job, so that its code can be collected."""
    sys.modules.pop(name, None)
    pkg, _, attr = name.rpartition(".")
    parent = sys.modules.get(pkg)
    if parent is not None and attr in parent.__dict__:
        delattr(parent, attr)


def run(board):
    App(board).run()
