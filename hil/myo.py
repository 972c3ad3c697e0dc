"""Emulated Myo armband: a BLE peripheral behind the emulated `bluetooth` module.

Its attribute table is the armband's own (`TABLE`, hil/gatt.py numbers it): the GAP and
GATT services of its Nordic SoftDevice, device information, battery, and the Myo
services of Thalmic's protocol header myohw.h (control, IMU, classifier, FV, EMG) plus
the undocumented 0006 service, at the handles real clients address them by (myo-raw
writes the CCCDs 0x1d, 0x24, 0x28; dl-myo's profile lists every handle as BlueZ shows
it). It answers GATT requests with IRQ events after radio-like delays, takes every
command of myohw.h (set mode with EMG, IMU and classifier modes; vibrate; deep sleep;
extended vibrate; sleep mode; unlock; user action) and the LED command real clients
send, and streams what it was asked for: EMG from its source at the source's native
timing (mode 0x01 on 0104 at 50 Hz; 0x02 and 0x03 on 0105..0405 at 200 Hz), IMU data at
50 Hz on 0402, motion events on 0502 and classifier events on 0103 (indications).
Faults for tests: dropped or corrupted EMG notifications, disconnects, sleep, coming back
with another firmware version, going to sleep when never-sleep was not set, stalls.

Notifications travel at connection events: each reaches the central at the first event
of the link's connection interval at or after the armband produced it (the interval the
central asked for in gap_connect, else NimBLE's initial 30-50 ms: 45 ms), so they come in
bursts. `stall()` makes the link lose its connection events for a while (interference):
the armband queues what it produces (QUEUE_MAX notifications, the rest lost) and the
queue arrives in one burst after the stall; a stall past the supervision timeout ends
the link. Indications wait for the previous one's confirmation (one per connection
event, ATT allows one outstanding).

Where myohw.h is silent the choices are stated beside them (command length checks, the
timed unlock, what a replay cannot produce). Event payload layouts are the ones
hil/mp/bluetooth.py decodes.
"""

from __future__ import annotations

import heapq
import math
import random
import struct
import threading

from hil import gatt
from hil.emg_source import Replay
from hil.gatt import INDICATE, NOTIFY, READ, WRITE, CharDef, ServiceDef, uuid16
from host.firmware import use_firmware

use_firmware()
from core import myo  # noqa: E402

# IRQ event numbers (MicroPython bluetooth)
SCAN_RESULT, SCAN_DONE, PERIPHERAL_CONNECT, PERIPHERAL_DISCONNECT = 5, 6, 7, 8
SERVICE_RESULT, SERVICE_DONE, CHAR_RESULT, CHAR_DONE = 9, 10, 11, 12
DSC_RESULT, DSC_DONE, READ_RESULT, READ_DONE, WRITE_DONE, NOTIFY_EV = 13, 14, 15, 16, 17, 18
INDICATE_EV, MTU_EXCHANGED = 19, 21
# request opcodes (hil/mp/bluetooth.py): below 11 the rig routes them to the armband
OP_MTU, OP_ACTIVE, OP_SCAN, OP_SCAN_STOP, OP_CONNECT, OP_DISCONNECT = 0, 1, 2, 3, 4, 5
OP_DISC_SVC, OP_DISC_CHR, OP_DISC_DSC, OP_READ, OP_WRITE = 6, 7, 8, 9, 10

ADDRESS = bytes.fromhex("c0ffee000001")
HOP_US = 7_500  # one connection interval: a GATT round trip takes at least this
ADV_INTERVAL_US = 100_000
DEFAULT_INTERVAL_US = 45_000  # NimBLE's initial connection interval is 30-50 ms
QUEUE_MAX = 24  # notifications the armband holds while no connection event gets through
SUPERVISION_US = 2_000_000  # no connection event for this long: the link is lost
ATT_MTU = 23  # the nRF51's S110 SoftDevice supports no larger ATT MTU
IMU_PERIOD_US = 20_000  # MYOHW_DEFAULT_IMU_SAMPLE_RATE: 50 Hz
UNLOCK_TIMED_US = 2_000_000  # myohw.h: "re-lock after a fixed timeout" (not given: 2 s)
# ATT errors
E_INVALID_HANDLE, E_READ_NOT_PERMITTED, E_WRITE_NOT_PERMITTED = 0x01, 0x02, 0x03
E_INVALID_LENGTH = 0x0D

# myohw.h commands (the LED command 0x06 is undocumented; dl-myo and pymyo send it)
CMD_SET_MODE, CMD_VIBRATE, CMD_DEEP_SLEEP, CMD_LED, CMD_VIBRATE2 = 0x01, 0x03, 0x04, 0x06, 0x07
CMD_SLEEP_MODE, CMD_UNLOCK, CMD_USER_ACTION = 0x09, 0x0A, 0x0B
EMG_NONE, EMG_FILTERED, EMG_SEND, EMG_RAW = 0x00, 0x01, 0x02, 0x03
IMU_DATA_MODES = (0x01, 0x03, 0x04)  # send data, send all, send raw
IMU_EVENT_MODES = (0x02, 0x03)  # send events, send all
CLASSIFIER_ARM_SYNCED, CLASSIFIER_ARM_UNSYNCED, CLASSIFIER_POSE = 0x01, 0x02, 0x03
CLASSIFIER_UNLOCKED, CLASSIFIER_LOCKED, CLASSIFIER_SYNC_FAILED = 0x04, 0x05, 0x06


def uuid128(short: int) -> bytes:
    """Little-endian bytes of the Myo's 128-bit UUID for a 16-bit short id."""
    text = (myo.UUID_BASE % short).replace("-", "")
    return bytes.fromhex(text)[::-1]


def fw_info(serial: bytes = bytes.fromhex("0100eeffc0c0"), unlock_pose: int = 0x0005,
            sku: int = 1) -> bytes:
    """myohw_fw_info_t (20 bytes): serial number, unlock pose (double tap), built-in
    classifier 0 active, no custom classifier, notifications (not indications) for the
    streams, SKU (1: black Myo), reserved zeros."""
    return struct.pack("<6sH5B7x", serial, unlock_pose, 0, 0, 0, 0, sku)


def table(name: bytes = b"Myo", battery: int = 0x55) -> list[ServiceDef]:
    """The armband's services in table order (handles: hil/gatt.py numbers them from 1)."""
    std = uuid16
    return [
        ServiceDef(std(0x1800), [  # GAP: device name, appearance, preferred parameters
            CharDef(std(0x2A00), READ | WRITE, name),
            CharDef(std(0x2A01), READ, b"\x00\x00"),
            CharDef(std(0x2A04), READ, struct.pack("<4H", 6, 12, 0, 400)),
        ]),
        ServiceDef(std(0x1801), [CharDef(std(0x2A05), INDICATE)]),  # service changed
        ServiceDef(std(0x180A), [CharDef(std(0x2A29), READ, b"Thalmic Labs")]),
        ServiceDef(std(0x180F), [CharDef(std(0x2A19), READ | NOTIFY, bytes((battery,)))]),
        ServiceDef(uuid128(myo.CONTROL_SERVICE), [
            CharDef(uuid128(0x0101), READ, fw_info()),
            CharDef(uuid128(myo.FIRMWARE_CHAR), READ),
            CharDef(uuid128(myo.COMMAND_CHAR), WRITE),
        ]),
        ServiceDef(uuid128(0x0002), [CharDef(uuid128(0x0402), NOTIFY),  # IMU data
                                     CharDef(uuid128(0x0502), INDICATE)]),  # motion events
        ServiceDef(uuid128(0x0003), [CharDef(uuid128(0x0103), INDICATE)]),  # classifier
        ServiceDef(uuid128(myo.FV_SERVICE), [CharDef(uuid128(myo.FV_CHAR), NOTIFY)]),
        ServiceDef(uuid128(myo.EMG_SERVICE), [CharDef(uuid128(c), NOTIFY)
                                              for c in myo.EMG_CHARS]),
        ServiceDef(uuid128(0x0006), [CharDef(uuid128(0x0602), INDICATE)]),  # undocumented
    ]


# value handles of the armband, as its table gives them
_DB = gatt.Database(table())
NAME_H = _DB.find(uuid16(0x2A00)).value  # 0x03
BATTERY_H = _DB.find(uuid16(0x2A19)).value  # 0x11
INFO_H = _DB.find(uuid128(0x0101)).value  # 0x15
FIRMWARE_H = _DB.find(uuid128(myo.FIRMWARE_CHAR)).value  # 0x17
COMMAND_H = _DB.find(uuid128(myo.COMMAND_CHAR)).value  # 0x19
IMU_H = _DB.find(uuid128(0x0402)).value  # 0x1c
MOTION_H = _DB.find(uuid128(0x0502)).value  # 0x1f
CLASSIFIER_H = _DB.find(uuid128(0x0103)).value  # 0x23
FV_H = _DB.find(uuid128(myo.FV_CHAR)).value  # 0x27
EMG_H = tuple(_DB.find(uuid128(c)).value for c in myo.EMG_CHARS)  # 0x2b, 0x2e, 0x31, 0x34


class EmulatedMyo:
    """The armband. `request()` takes the central's operations; `events_until(t)` gives
    every IRQ event (time, code, payload) the central's radio receives up to t."""

    def __init__(self, source: Replay | None, *, firmware=(1, 5, 1970, 2), seed: int = 0,
                 sleep_after_s: float = 60.0, name: bytes = b"Myo"):
        self.source = source
        self.firmware = tuple(firmware)
        self.db = gatt.Database(table(name))
        # held by whoever drives the armband from another thread than its clock's (a
        # bleak backend's pump, a test scripting taps): one caller at a time
        self.lock = threading.RLock()
        self.clock_us = 0  # the latest time it was told about
        self._events: list[tuple[int, int, int, bytes]] = []
        self._seq = 0
        self.conn: int | None = None
        self._next_conn = 1
        self.awake = True
        self.deep_sleep = False  # myohw_command_deep_sleep: only USB (wake()) brings it back
        self.emg_mode = EMG_NONE
        self.imu_mode = 0
        self.classifier_mode = 0
        self.never_sleep = False
        self.vibrations = 0  # vibrate commands with a vibration in them, and vibrate2's
        self.vibrate2_steps: list[tuple[int, int]] = []  # the last extended vibration
        self.led: tuple[bytes, bytes] | None = None  # (logo RGB, status bar RGB)
        self.locked = True
        self._relock_at: int | None = None
        self.user_actions = 0
        self.commands: list[bytes] = []
        self.scanning_until: int | None = None
        self._scan_active = False
        self.scans = 0  # scan requests seen (a central with a stored address never scans)
        self._next_adv = 0
        self.drop_p = 0.0
        self.corrupt_p = 0.0
        self._rng = random.Random(seed)
        self.sleep_after_us = round(sleep_after_s * 1e6)
        self._stream_since: int | None = None
        self._stream_started = False
        self.unavailable_mode: int | None = None  # an EMG mode the source cannot produce
        self.sent = 0  # EMG notifications sent
        self.last_sent_us: int | None = None
        self.dropped = 0
        self.corrupted = 0  # corrupted notifications produced ...
        self.corrupted_delivered = 0  # ... and those that reached the central
        self._corrupt_seqs: set[int] = set()
        self.imu_sent = 0
        self._imu_next: int | None = None
        self._indicate_free = 0  # when the next indication may go (the last one confirmed)
        self._adv_resume = 0
        self._connecting: tuple[int, int, int] | None = None  # (requested, deadline, type)
        self.interval_us: int | None = None  # forced connection interval (tests)
        self._ci = DEFAULT_INTERVAL_US  # the link's interval
        self._asked_ci = 0  # what the central asked for in gap_connect (0: nothing)
        self._anchor = 0  # a connection event's time: they fall every _ci from here
        self._stall: tuple[int, int] | None = None
        self._loss_at: int | None = None
        self.queued = 0  # notifications held over a stall
        self.lost_in_stall = 0

    # state --------------------------------------------------------------------------------

    def subscribed(self) -> list[int]:
        """Value handles whose CCCD the central has set (notify or indicate)."""
        return sorted(c.value for h, c in self.db.cccds.items()
                      if self.db.attrs[h].value != b"\x00\x00")

    def _cccd_bits(self, value_handle: int) -> int:
        c = self.db.chars[value_handle]
        assert c.cccd is not None
        return int.from_bytes(self.db.attrs[c.cccd].value[:2], "little")

    def set_battery(self, t_us: int, level: int) -> None:
        """The battery level changes; a subscribed central is notified."""
        self.db.attrs[BATTERY_H].value = bytes((level,))
        if self.conn is not None and self._cccd_bits(BATTERY_H) & 1:
            self._notify(t_us, BATTERY_H, bytes((level,)))

    # faults ------------------------------------------------------------------------------

    def disconnect(self, t_us: int, readvertise_s: float = 0.3) -> None:
        """Link loss (out of range, radio interference)."""
        if self.conn is not None:
            self._emit(t_us, PERIPHERAL_DISCONNECT, struct.pack("<HB", self.conn, 0) + ADDRESS)
        self._drop_link()
        self._adv_resume = t_us + round(readvertise_s * 1e6)

    def central_lost(self, t_us: int, supervision_s: float = 0.5) -> None:
        """The central vanished without a word (its power was cut): the link's supervision
        timeout ends it on this side, then the armband advertises again. Nothing in flight
        reaches anyone; the stream's clock runs on."""
        self._drop_link()
        self._events.clear()
        self.scanning_until = None
        self._adv_resume = t_us + round(supervision_s * 1e6)
        self._connecting = None  # its pending connection died with it

    def stall(self, t_us: int, duration_s: float) -> None:
        """No connection event gets through from t_us for duration_s."""
        end = t_us + round(duration_s * 1e6)
        self._stall = (t_us, end)
        if end - t_us >= SUPERVISION_US:
            self._loss_at = t_us + SUPERVISION_US

    def _event_at(self, t: int) -> int:
        """The first connection event at or after t."""
        ci = self._ci
        k = -(-(t - self._anchor) // ci)
        return self._anchor + k * ci

    def sleep(self, t_us: int) -> None:
        """The armband falls asleep: stops streaming, drops the link, stops advertising."""
        self.disconnect(t_us)
        self.awake = False

    def wake(self, t_us: int, firmware: tuple | None = None) -> None:
        """Back (possibly after a firmware update, or plugged into USB after a deep sleep)
        and advertising again."""
        self.awake = True
        self.deep_sleep = False
        self._adv_resume = t_us
        if firmware is not None:
            self.firmware = tuple(firmware)

    def tap(self, t_us: int, direction: int = 0, count: int = 1) -> None:
        """The wearer taps the armband: a motion event, if the IMU mode sends events."""
        if self.imu_mode in IMU_EVENT_MODES:
            self._indicate(t_us, MOTION_H, bytes((0x00, direction, count)))

    def classifier_event(self, t_us: int, kind: int, data: bytes = b"\x00\x00") -> None:
        """An onboard classifier event (myohw_classifier_event_t: type, 2 bytes of data),
        sent when the classifier is enabled: arm synced (arm, x direction), pose (u16)."""
        if self.classifier_mode == 1:
            self._indicate(t_us, CLASSIFIER_H, bytes((kind,)) + bytes(data[:2]).ljust(2, b"\0"))

    def pose(self, t_us: int, pose: int) -> None:
        self.classifier_event(t_us, CLASSIFIER_POSE, struct.pack("<H", pose))

    def _drop_link(self) -> None:
        self.conn = None
        self.emg_mode = EMG_NONE
        self.imu_mode = 0
        self.classifier_mode = 0
        self.never_sleep = False
        self.locked = True
        self._relock_at = None
        self._stream_since = None
        self._imu_next = None
        for h in self.db.cccds:  # the armband bonds with no one: CCCDs reset per link
            self.db.attrs[h].value = b"\x00\x00"

    # central's requests ------------------------------------------------------------------

    def request(self, t: int, op: int, payload: bytes) -> None:
        self.clock_us = max(self.clock_us, t)
        if op == OP_ACTIVE:
            return
        if op == OP_SCAN:
            self.scans += 1
            duration_ms, active = struct.unpack_from("<iB", payload)
            self._scan_active = bool(active)
            self.scanning_until = t + max(duration_ms, 0) * 1000
            self._next_adv = t + HOP_US
        elif op == OP_SCAN_STOP:
            if self.scanning_until is not None:
                self.scanning_until = None
                self._emit(t + 1000, SCAN_DONE, b"")
        elif op == OP_CONNECT:
            addr_type, timeout_ms, _min_ci, max_ci = struct.unpack_from("<BIII", payload)
            addr = payload[13:19]
            self._asked_ci = max_ci
            if addr != ADDRESS:  # another address: nothing ever answers
                self._emit(t + timeout_ms * 1000, PERIPHERAL_DISCONNECT,
                           struct.pack("<HB", 0xFFFF, addr_type) + bytes(addr))
            else:  # the radio keeps initiating until the armband advertises, or times out
                self._connecting = (t, t + timeout_ms * 1000, addr_type)
                self._try_connect(t)
        elif op == OP_DISCONNECT:
            (conn,) = struct.unpack_from("<H", payload)
            if conn == self.conn:
                self._emit(t + HOP_US, PERIPHERAL_DISCONNECT,
                           struct.pack("<HB", conn, 0) + ADDRESS)
                self._drop_link()
                self._adv_resume = t + HOP_US
        elif op in (OP_MTU, OP_DISC_SVC, OP_DISC_CHR, OP_DISC_DSC, OP_READ, OP_WRITE):
            self._gatt(t, op, payload)
        # other requests (the radio's configuration, server-side calls) are not the
        # armband's business

    def _gatt(self, t: int, op: int, payload: bytes) -> None:
        (conn,) = struct.unpack_from("<H", payload)
        if conn != self.conn:
            return  # the link is gone: the request dies with it
        at = t + HOP_US
        db = self.db
        if op == OP_DISC_SVC:
            uuid = bytes(payload[2:]) or None
            for start, end, u in db.discover_services(uuid):
                self._emit(at, SERVICE_RESULT, struct.pack("<HHH", conn, start, end) + u)
                at += HOP_US
            self._emit(at, SERVICE_DONE, struct.pack("<HH", conn, 0))
        elif op == OP_DISC_CHR:
            _, start, end = struct.unpack_from("<HHH", payload)
            uuid = bytes(payload[6:]) or None
            for last, value, props, u in db.discover_characteristics(start, end, uuid):
                self._emit(at, CHAR_RESULT, struct.pack("<HHHB", conn, last, value, props) + u)
                at += HOP_US
            self._emit(at, CHAR_DONE, struct.pack("<HH", conn, 0))
        elif op == OP_DISC_DSC:
            _, start, end = struct.unpack_from("<HHH", payload)
            for h, u in db.discover_descriptors(start, end):
                self._emit(at, DSC_RESULT, struct.pack("<HH", conn, h) + u)
                at += HOP_US
            self._emit(at, DSC_DONE, struct.pack("<HH", conn, 0))
        elif op == OP_READ:
            _, handle = struct.unpack_from("<HH", payload)
            status, value = self._read(handle)
            if not status:
                self._emit(at, READ_RESULT, struct.pack("<HH", conn, handle) + value)
            self._emit(at, READ_DONE, struct.pack("<HHH", conn, handle, status))
        elif op == OP_WRITE:
            _, handle, mode = struct.unpack_from("<HHB", payload)
            data = bytes(payload[5:5 + ATT_MTU - 3])  # the central's stack cuts at the MTU
            status = self._write(t, handle, data, mode)
            if mode == 1:
                self._emit(at, WRITE_DONE, struct.pack("<HHH", conn, handle, status))
        elif op == OP_MTU:
            self._emit(at, MTU_EXCHANGED, struct.pack("<HH", conn, ATT_MTU))

    def _read(self, handle: int) -> tuple[int, bytes]:
        a = self.db.attrs.get(handle)
        if a is None:
            return E_INVALID_HANDLE, b""
        if not a.flags & READ:
            return E_READ_NOT_PERMITTED, b""
        if handle == FIRMWARE_H:
            return 0, struct.pack("<4H", *self.firmware)
        return 0, a.value[:ATT_MTU - 1]  # a Read Response carries at most MTU - 1 bytes

    def _write(self, t: int, handle: int, data: bytes, mode: int) -> int:
        a = self.db.attrs.get(handle)
        if a is None:
            return E_INVALID_HANDLE
        if handle in self.db.cccds:
            if len(data) != 2:
                return E_INVALID_LENGTH
            a.value = data
            self._maybe_stream(t)
            return 0
        if not a.flags & (WRITE | gatt.WRITE_NO_RESPONSE):
            return E_WRITE_NOT_PERMITTED
        if mode == 0 and not a.flags & gatt.WRITE_NO_RESPONSE:
            return 0  # a Write Command to a write-request-only value: the stack drops it
        if handle == NAME_H:
            a.value = data
            return 0
        if len(data) < 2:
            return E_INVALID_LENGTH
        self.commands.append(data)
        self._command(t, data)
        return 0

    def _command(self, t: int, data: bytes) -> None:
        """One myohw.h command. The armband reads the fields its command needs from what
        was written; the header's payload size is not held against the length (clients
        disagree on it for vibrate2: pymyo says 20 for 18 bytes, dl-myo 3 for one step).
        A command too short for its fields, or unknown, is accepted and does nothing."""
        cmd, body = data[0], data[2:]
        if cmd == CMD_SET_MODE and len(body) >= 3:
            self.emg_mode, self.imu_mode, self.classifier_mode = body[0], body[1], body[2]
            if self.classifier_mode != 1:
                self.locked = True
            self._imu_next = (self._event_at(t + HOP_US)
                              if self.imu_mode in IMU_DATA_MODES else None)
            self._maybe_stream(t)
        elif cmd == CMD_SLEEP_MODE and body:
            self.never_sleep = body[0] == 1
        elif cmd == CMD_VIBRATE and body:
            if body[0] in (1, 2, 3):
                self.vibrations += 1
        elif cmd == CMD_VIBRATE2:
            steps = [struct.unpack_from("<HB", body, 3 * i) for i in range(min(len(body) // 3, 6))]
            self.vibrate2_steps = steps
            if any(d and s for d, s in steps):
                self.vibrations += 1
        elif cmd == CMD_LED and len(body) >= 6:
            self.led = (bytes(body[:3]), bytes(body[3:6]))
        elif cmd == CMD_DEEP_SLEEP:
            self.sleep(t + HOP_US)  # off until USB power: wake()
            self.deep_sleep = True
        elif cmd == CMD_UNLOCK and body:
            self._unlock(t, body[0])
        elif cmd == CMD_USER_ACTION and body:
            self.user_actions += 1

    def _unlock(self, t: int, kind: int) -> None:
        was = self.locked
        self.locked = kind == 0
        self._relock_at = t + UNLOCK_TIMED_US if kind == 1 else None
        if was != self.locked:
            self.classifier_event(t + HOP_US, CLASSIFIER_LOCKED if self.locked
                                  else CLASSIFIER_UNLOCKED)

    def _maybe_stream(self, t: int) -> None:
        mode = self._source_mode()
        if mode and self._streaming_chars() and self._stream_since is None:
            self._stream_since = t
            if self.source is not None and not self._stream_started:
                self.source.start(t + HOP_US, mode)
                self._stream_started = True

    def _source_mode(self) -> int:
        """The recording's mode if it can serve the EMG mode asked for, else 0. Modes 0x02
        and 0x03 carry the same payload on the same characteristics (band-passed or not:
        a replay cannot undo the armband's filter, so both replay the recording)."""
        want = EMG_RAW if self.emg_mode == EMG_SEND else self.emg_mode
        if want not in (EMG_FILTERED, EMG_RAW):
            return 0
        if self.source is not None and self.source.emg_mode != want:
            self.unavailable_mode = self.emg_mode
            return 0
        return want

    def _streaming_chars(self) -> list[int]:
        want = EMG_RAW if self.emg_mode == EMG_SEND else self.emg_mode
        handles = EMG_H if want == EMG_RAW else (FV_H,) if want == EMG_FILTERED else ()
        return [h for h in handles if self._cccd_bits(h) & 1]

    # what the central's radio hears ------------------------------------------------------

    def _advertising(self, t: int) -> bool:
        return self.awake and self.conn is None and t >= self._adv_resume

    def _emit(self, t: int, code: int, payload: bytes) -> None:
        self._seq += 1
        heapq.heappush(self._events, (t, self._seq, code, payload))

    def _try_connect(self, t: int) -> None:
        """A pending connection completes at the first advertisement inside its window."""
        if self._connecting is None:
            return
        t_req, deadline, addr_type = self._connecting
        at = max(t_req, self._adv_resume)
        if self.awake and self.conn is None and at <= min(t, deadline):
            self._connecting = None
            self.conn = self._next_conn
            self._next_conn += 1
            ci = self.interval_us or self._asked_ci or DEFAULT_INTERVAL_US
            self._ci = min(max(ci, 7_500), 4_000_000)  # what BLE allows
            self._anchor = at + 4 * HOP_US
            self._stall = None
            self._loss_at = None
            self._emit(at + 4 * HOP_US, PERIPHERAL_CONNECT,
                       struct.pack("<HB", self.conn, 0) + ADDRESS)
        elif t >= deadline:
            self._connecting = None
            self._emit(deadline, PERIPHERAL_DISCONNECT,
                       struct.pack("<HB", 0xFFFF, addr_type) + ADDRESS)

    def events_until(self, t: int) -> list[tuple[int, int, bytes]]:
        self.clock_us = max(self.clock_us, t)
        if self._loss_at is not None and self._loss_at <= t:
            at, self._loss_at = self._loss_at, None
            self._stall = None
            self.disconnect(at)  # the supervision timeout ended the link
        self._try_connect(t)
        self._advertise(t)
        if self._relock_at is not None and self._relock_at <= t:
            self._unlock(self._relock_at, 0)
        self._stream(t)
        self._stream_imu(t)
        out = []
        while self._events and self._events[0][0] <= t:
            te, seq, code, payload = heapq.heappop(self._events)
            if seq in self._corrupt_seqs:
                self._corrupt_seqs.discard(seq)
                self.corrupted_delivered += 1
            out.append((te, code, payload))
        return out

    def _advertise(self, t: int) -> None:
        if self.scanning_until is None:
            return
        while self._next_adv <= min(t, self.scanning_until):
            if self._advertising(self._next_adv):
                # ADV_IND: flags, then the control service in an incomplete list of
                # 128-bit UUIDs, last (myo-raw finds the armband by that ending); an
                # active scan also gets the scan response with the name
                adv = bytes((2, 0x01, 0x06, 17, 0x06)) + uuid128(myo.CONTROL_SERVICE)
                self._emit(self._next_adv, SCAN_RESULT,
                           ADDRESS + struct.pack("<BBb", 0, 0, -60) + adv)
                if self._scan_active:
                    name = self.db.attrs[NAME_H].value
                    self._emit(self._next_adv + 500, SCAN_RESULT, ADDRESS + struct.pack(
                        "<BBb", 0, 4, -60) + bytes((len(name) + 1, 0x09)) + name)
            self._next_adv += ADV_INTERVAL_US
        if t >= self.scanning_until:
            self._emit(self.scanning_until, SCAN_DONE, b"")
            self.scanning_until = None

    def _link_event(self, t_n: int) -> int | None:
        """When a notification produced at t_n reaches the central: the first connection
        event after it, or after a stall (None: lost, the stall's queue was full)."""
        t_ev = self._event_at(t_n)
        stall = self._stall
        if stall is not None and stall[0] <= t_ev < stall[1]:
            if self.queued >= QUEUE_MAX:
                self.lost_in_stall += 1
                return None
            self.queued += 1
            return self._event_at(stall[1])  # the queue goes out at the first event after
        if stall is not None and t_ev >= stall[1]:
            self._stall = None
            self.queued = 0
        return t_ev

    def _notify(self, t_n: int, handle: int, payload: bytes) -> int | None:
        """Send a notification produced at t_n; returns when it reaches the central."""
        t_ev = self._link_event(t_n)
        if t_ev is None or self.conn is None:
            return None
        self._emit(t_ev, NOTIFY_EV, struct.pack("<HH", self.conn, handle) + payload)
        return t_ev

    def _indicate(self, t_n: int, handle: int, payload: bytes) -> None:
        if self.conn is None or not self._cccd_bits(handle) & 2:
            return
        t_ev = self._link_event(max(t_n, self._indicate_free))
        if t_ev is None:
            return
        self._indicate_free = t_ev + self._ci  # confirmed at the next connection event
        self._emit(t_ev, INDICATE_EV, struct.pack("<HH", self.conn, handle) + payload)

    def _stream(self, t: int) -> None:
        if self.source is None or not self._stream_started:
            return
        notes = self.source.due(t)  # the armband's clock runs whether anyone listens or not
        if self._stream_since is None or self.conn is None:
            return
        if not self.never_sleep and t - self._stream_since > self.sleep_after_us:
            self.sleep(t)
            return
        mode = self._source_mode()
        for t_n, char, payload in notes:
            handle = FV_H if mode == EMG_FILTERED else EMG_H[char] if mode == EMG_RAW else 0
            if not handle or not self._cccd_bits(handle) & 1:
                continue
            if self.drop_p and self._rng.random() < self.drop_p:
                self.dropped += 1
                continue
            bad = bool(self.corrupt_p) and self._rng.random() < self.corrupt_p
            if bad:
                payload = payload[: self._rng.randrange(len(payload))] if self._rng.random() < 0.5 \
                    else payload + bytes(self._rng.randrange(1, 8))
                self.corrupted += 1
            t_ev = self._notify(t_n, handle, payload)
            if t_ev is None:
                continue
            if bad:
                self._corrupt_seqs.add(self._seq)
            self.sent += 1
            self.last_sent_us = t_ev

    def _stream_imu(self, t: int) -> None:
        """IMU data at 50 Hz (myohw_imu_data_t): the forearm at rest, turning slowly
        about the armband's z axis (10 deg/s), gravity along z. A smooth, checkable
        motion: unit quaternion, 1 g, a constant gyroscope reading."""
        if self._imu_next is None or self.conn is None:
            return
        while self._imu_next <= t:
            tn = self._imu_next
            self._imu_next += IMU_PERIOD_US
            if not self._cccd_bits(IMU_H) & 1:
                continue
            angle = math.radians(10.0) * tn / 1e6
            w, z = math.cos(angle / 2), math.sin(angle / 2)
            payload = struct.pack("<10h", round(w * 16384), 0, 0, round(z * 16384),
                                  0, 0, 2048, 0, 0, 160)
            if self._notify(tn, IMU_H, payload) is not None:
                self.imu_sent += 1
