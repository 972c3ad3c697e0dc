"""The host computer's Bluetooth adapter, as the device's GATT server sees it: a remote
central that connects, pairs (bonds or not), writes the link's RX characteristic and
receives its TX notifications. Thread-safe: a host program drives it from its own
thread while the rig runs the firmware.

hil/bleak_backend.py puts bleak's BleakClient interface on top of it.
"""

from __future__ import annotations

import heapq
import struct
import threading
from collections.abc import Callable

CENTRAL_CONNECT, CENTRAL_DISCONNECT, GATTS_WRITE, ENCRYPTION_UPDATE = 1, 2, 3, 28
OP_GATTS_REGISTER, OP_ADVERTISE, OP_GATTS_NOTIFY = 11, 12, 13
HOST_ADDRESS = bytes.fromhex("a0b0c0d0e0f0")
HOP_US = 7_500


class EmulatedHostAdapter:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._actions: list[tuple[str, bytes]] = []  # host thread -> rig thread
        self._events: list[tuple[int, int, int, bytes]] = []
        self._seq = 0
        self.chars: dict[bytes, tuple[int, int]] = {}  # uuid (LE bytes) -> (handle, flags)
        self.advertising = False
        self.conn: int | None = None
        self._next_conn = 0x40
        self.on_notify: Callable[[int, bytes], None] | None = None
        self.connected = threading.Event()
        self.disconnected = threading.Event()

    # host thread ---------------------------------------------------------------------

    def connect(self) -> None:
        self._act("connect")

    def pair(self, bond: bool = True) -> None:
        self._act("pair" if bond else "encrypt-only")

    def write(self, uuid_le: bytes, data: bytes) -> None:
        self._act("write", uuid_le + bytes(data))

    def disconnect(self) -> None:
        self._act("disconnect")

    def _act(self, what: str, data: bytes = b"") -> None:
        with self._lock:
            self._actions.append((what, data))

    # rig thread ------------------------------------------------------------------------

    def request(self, t: int, op: int, payload: bytes) -> None:
        if op == OP_GATTS_REGISTER:  # entries: kind (1: characteristic), handle, flags, uuid
            self.chars = {}
            i = 0
            while i < len(payload):
                kind, handle, flags, n = struct.unpack_from("<BHHB", payload, i)
                if kind == 1:
                    self.chars[bytes(payload[i + 6:i + 6 + n])] = (handle, flags)
                i += 6 + n
        elif op == OP_ADVERTISE:
            interval, connectable = struct.unpack_from("<iB", payload)
            self.advertising = interval >= 0 and bool(connectable)
        elif op == OP_GATTS_NOTIFY:
            conn, handle = struct.unpack_from("<HH", payload)
            if conn == self.conn and self.on_notify is not None:
                self.on_notify(handle, bytes(payload[4:]))

    def events_until(self, t: int) -> list[tuple[int, int, bytes]]:
        with self._lock:
            actions, self._actions = self._actions, []
        for what, data in actions:
            self._apply(t, what, data)
        out = []
        while self._events and self._events[0][0] <= t:
            te, _, code, payload = heapq.heappop(self._events)
            out.append((te, code, payload))
        return out

    def _apply(self, t: int, what: str, data: bytes) -> None:
        at = t + HOP_US
        if what == "connect":
            if self.advertising and self.conn is None:
                self.conn = self._next_conn
                self._next_conn += 1
                self.advertising = False  # a connectable advertiser stops once connected
                self._emit(at, CENTRAL_CONNECT, struct.pack("<HB", self.conn, 0) + HOST_ADDRESS)
                self.connected.set()
        elif what in ("pair", "encrypt-only") and self.conn is not None:
            bonded = 1 if what == "pair" else 0
            self._emit(at + 4 * HOP_US, ENCRYPTION_UPDATE,
                       struct.pack("<HBBBB", self.conn, 1, 0, bonded, 16))
        elif what == "write" and self.conn is not None:
            uuid, value = data[:16], data[16:]
            if uuid in self.chars:
                handle, _ = self.chars[uuid]
                self._emit(at, GATTS_WRITE, struct.pack("<HH", self.conn, handle) + value)
        elif what == "disconnect" and self.conn is not None:
            self._emit(at, CENTRAL_DISCONNECT, struct.pack("<HB", self.conn, 0) + HOST_ADDRESS)
            self.conn = None
            self.disconnected.set()

    def _emit(self, t: int, code: int, payload: bytes) -> None:
        self._seq += 1
        heapq.heappush(self._events, (t, self._seq, code, payload))
