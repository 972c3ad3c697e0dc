"""Myo armband over MicroPython's `bluetooth` (GATT client, central role).

scan for the control service (or connect to a stored address) -> connect -> discover
characteristics and CCCDs -> read firmware version -> never sleep -> enable notifications
-> set EMG mode -> read battery -> vibrate once -> stream. On any loss:
reconnect with bounded exponential backoff. The first armband a scan finds is, once it
streams, handed to `on_address` (the app saves it: the next boot connects to it without
scanning).

The IRQ handler only copies: EMG notifications go straight to `on_emg(char, data)`
(which copies into the core's ring), everything else lands in preallocated fields; the
state machine runs in poll(), from the control task.
"""
import struct
from array import array

from micropython import const

from core import myo
from core.ticks import add, diff
from drivers.bleutil import advertises, le_bytes

_IRQ_SCAN_RESULT = const(5)
_IRQ_SCAN_DONE = const(6)
_IRQ_PERIPHERAL_CONNECT = const(7)
_IRQ_PERIPHERAL_DISCONNECT = const(8)
_IRQ_GATTC_SERVICE_DONE = const(10)
_IRQ_GATTC_CHARACTERISTIC_RESULT = const(11)
_IRQ_GATTC_CHARACTERISTIC_DONE = const(12)
_IRQ_GATTC_DESCRIPTOR_RESULT = const(13)
_IRQ_GATTC_DESCRIPTOR_DONE = const(14)
_IRQ_GATTC_READ_RESULT = const(15)
_IRQ_GATTC_READ_DONE = const(16)
_IRQ_GATTC_WRITE_DONE = const(17)
_IRQ_GATTC_NOTIFY = const(18)

IDLE = const(0)
SCANNING = const(1)
CONNECTING = const(2)
DISCOVERING = const(3)
CONFIGURING = const(4)
STREAMING = const(5)
BACKOFF = const(6)

_CCCD = const(0x2902)
_BATTERY_CHAR = const(0x2A19)
_STEP_TIMEOUT_US = const(3000000)
_BACKOFF_MIN_US = const(250000)
# A short connection interval: at NimBLE's initial 30-50 ms the armband's 100
# notifications/s arrive in bursts of 3-5 and every frame waits for the next burst.
_CI_MIN_US = const(7500)
_CI_MAX_US = const(15000)
_BACKOFF_MAX_US = const(4000000)

# characteristic slots: 0 command, 1 firmware, 2 fv (0104), 3..6 emg 0105..0405, 7 battery
_CMD = const(0)
_FW = const(1)
_FV = const(2)
_EMG0 = const(3)
_BAT = const(7)
_NSLOTS = const(8)


def _uuid16(bt, short):
    return bt.UUID(myo.UUID_BASE % short)


class MyoCentral:
    def __init__(self, bt, ble, emg_mode, on_emg, ticks_us, log, address=None,
                 on_address=None):
        self._ble = ble
        self.emg_mode = emg_mode
        self._on_emg = on_emg
        self._ticks = ticks_us
        self._log = log
        self._on_address = on_address  # on_address(addr): a scanned armband streams
        self._uuids = tuple(  # in slot order: _CMD, _FW, _FV, _EMG0.._EMG0+3, _BAT
            [_uuid16(bt, c) for c in (myo.COMMAND_CHAR, myo.FIRMWARE_CHAR, myo.FV_CHAR)]
            + [_uuid16(bt, c) for c in myo.EMG_CHARS] + [bt.UUID(_BATTERY_CHAR)])
        self._control = le_bytes(myo.UUID_BASE % myo.CONTROL_SERVICE)
        self._cccd = bt.UUID(_CCCD)
        self._value = array("H", [0] * _NSLOTS)
        self._cccd_h = array("H", [0] * _NSLOTS)
        self._addr = bytearray(6)
        self._addr_type = 0
        self._known = False
        if address is not None:
            self._addr[:] = address
            self._known = True
        self.firmware = bytearray(8)
        self.battery = -1
        self.state = IDLE
        self._conn = 0xFFFF
        self._pending = 0  # IRQ -> task: bit flags below
        self._step = 0
        self._deadline = 0
        self._backoff = _BACKOFF_MIN_US
        self._resume_at = 0
        self.connects = 0
        self.losses = 0
        self._found = False
        self._last_dsc_char = -1
        self.disconnect_reason = ""

    # IRQ context: copy, flag, return ---------------------------------------------------

    def irq(self, event, data):
        if event == _IRQ_GATTC_NOTIFY:
            conn, handle, payload = data
            v = self._value
            if handle == v[_FV]:
                self._on_emg(0, payload)
            else:
                for i in range(4):
                    if handle == v[_EMG0 + i]:
                        self._on_emg(i, payload)
                        return
        elif event == _IRQ_SCAN_RESULT:
            if not self._found and advertises(data[4], self._control):
                self._addr_type = data[0]
                self._addr[:] = data[1]
                self._found = True
        elif event == _IRQ_PERIPHERAL_CONNECT:
            self._conn = data[0]
            self._pending |= 1
        elif event == _IRQ_PERIPHERAL_DISCONNECT:
            self._conn = 0xFFFF
            self._pending |= 2
        elif event == _IRQ_GATTC_CHARACTERISTIC_RESULT:
            uuid = data[4]
            for i in range(_NSLOTS):
                if uuid == self._uuids[i]:
                    self._value[i] = data[2]
        elif event == _IRQ_GATTC_DESCRIPTOR_RESULT:
            if data[2] == self._cccd:
                # a CCCD belongs to the characteristic whose value handle precedes it
                best = -1
                for i in range(_NSLOTS):
                    h = self._value[i]
                    if h and h < data[1] and (best < 0 or h > self._value[best]):
                        best = i
                if best >= 0 and not self._cccd_h[best]:
                    self._cccd_h[best] = data[1]
        elif event == _IRQ_GATTC_READ_RESULT:
            handle, payload = data[1], data[2]
            if handle == self._value[_FW]:
                n = len(payload) if len(payload) < 8 else 8
                self.firmware[:n] = payload[:n]
            elif handle == self._value[_BAT] and len(payload):
                self.battery = payload[0]
        elif event in (_IRQ_GATTC_SERVICE_DONE, _IRQ_GATTC_CHARACTERISTIC_DONE,
                       _IRQ_GATTC_DESCRIPTOR_DONE, _IRQ_GATTC_READ_DONE,
                       _IRQ_GATTC_WRITE_DONE, _IRQ_SCAN_DONE):
            self._pending |= 4

    # control task ------------------------------------------------------------------------

    def start(self):
        """Radio on and connecting; the caller routes the radio's IRQs to irq()."""
        self._ble.active(True)
        self._scan_or_connect(self._ticks())

    def streaming(self):
        return self.state == STREAMING

    def cue(self):
        """A short vibration (a calibration's cue); nothing unless streaming."""
        if self.state == STREAMING:
            self._ble.gattc_write(self._conn, self._value[_CMD],
                                  bytes((myo.CMD_VIBRATE, 1, 1)), 0)

    def poll(self, now):
        p = self._pending
        self._pending = 0
        if p & 2 and self.state != BACKOFF:  # a loss we caused ourselves is already handled
            self._lost(now, "disconnected")
            return self.state
        st = self.state
        if st == BACKOFF:
            if diff(now, self._resume_at) >= 0:
                self._scan_or_connect(now)
        elif st == SCANNING:
            if self._found:
                self._ble.gap_scan(None)
                self._connect(now)
            elif p & 4 or self._late(now):  # scan finished with nothing
                self._retry(now, "no Myo found")
        elif st == CONNECTING:
            if p & 1:
                self.connects += 1
                self.state = DISCOVERING
                self._step = 0
                for i in range(_NSLOTS):
                    self._value[i] = 0
                    self._cccd_h[i] = 0
                self._ble.gattc_discover_characteristics(self._conn, 1, 0xFFFF)
                self._deadline = now
            elif self._late(now):
                self._retry(now, "connect timed out")
        elif st == DISCOVERING or st == CONFIGURING:
            if p & 4:
                self._advance(now)
            elif self._late(now):
                self._ble.gap_disconnect(self._conn)
                self._lost(now, "GATT step %d timed out" % self._step)
        return self.state

    def _late(self, now):
        return diff(now, self._deadline) > _STEP_TIMEOUT_US

    def _scan_or_connect(self, now):
        if self._known:
            self._connect(now)
        else:
            self._found = False
            self.state = SCANNING
            self._deadline = now
            self._ble.gap_scan(5000, 30000, 30000, True)

    def _connect(self, now):
        self.state = CONNECTING
        self._deadline = now
        self._ble.gap_connect(self._addr_type, self._addr, 2000, _CI_MIN_US, _CI_MAX_US)

    def _retry(self, now, why):
        self.state = BACKOFF
        self._resume_at = add(now, self._backoff)
        self._log("MYO", "%s; retry in %d ms" % (why, self._backoff // 1000))
        self._backoff = min(self._backoff * 2, _BACKOFF_MAX_US)

    def _lost(self, now, why):
        if self.state == STREAMING:
            self.losses += 1
        self.disconnect_reason = why
        self._retry(now, "link lost (%s)" % why)

    def _command(self, payload):
        self._ble.gattc_write(self._conn, self._value[_CMD], payload, 1)

    def _advance(self, now):
        """One GATT step done: issue the next. Writes wait for their WRITE_DONE."""
        self._deadline = now
        self._step += 1
        s = self._step
        v = self._value
        conn = self._conn
        if s == 1:
            if not (v[_CMD] and v[_FW] and v[_EMG0] and v[_FV]):
                self._ble.gap_disconnect(conn)
                self._lost(now, "not a Myo: characteristics missing")
                return
            self._ble.gattc_discover_descriptors(conn, min(v[_FV], v[_EMG0]), 0xFFFF)
        elif s == 2:
            self.state = CONFIGURING
            self._ble.gattc_read(conn, v[_FW])
        elif s == 3:
            fw = struct.unpack_from("<HHHH", self.firmware)
            self._log("MYO", "connected, firmware %d.%d.%d hw %d" % fw)
            self._command(bytes((myo.CMD_SLEEP_MODE, 1, 1)))  # never sleep
        elif 4 <= s <= 7:  # subscribe first, so no sample is lost once the mode is set
            slot = _FV if self.emg_mode == myo.EMG_FILTERED else _EMG0 + (s - 4)
            if self.emg_mode == myo.EMG_FILTERED and s > 4:
                self._pending |= 4  # only one characteristic to enable: skip on
                return
            self._ble.gattc_write(conn, self._cccd_h[slot] or v[slot] + 1, b"\x01\x00", 1)
        elif s == 8:
            self._command(myo.set_mode_command(self.emg_mode))
        elif s == 9:
            if v[_BAT]:
                self._ble.gattc_read(conn, v[_BAT])
            else:
                self._pending |= 4
        elif s == 10:
            self._command(bytes((myo.CMD_VIBRATE, 1, 1)))
        elif s == 11:
            self.state = STREAMING
            self._backoff = _BACKOFF_MIN_US
            self._log("MYO", "streaming EMG mode %d, battery %d%%" % (self.emg_mode, self.battery))
            report = self._on_address
            if report is not None and not self._known:  # found by a scan, proven a Myo
                self._on_address = None  # once per boot
                report(bytes(self._addr))
            # from now on this armband is the one: a reconnect goes to it directly, never
            # to whichever Myo a scan finds first (another patient's, in a clinic)
            self._known = True
