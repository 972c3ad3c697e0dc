"""The emulated radio between MicroPython instances: what the air and the other devices'
stacks do for each instance's emulated `bluetooth` module (hil/mp/bluetooth.py over
hil/mp/radiolink.py), in real time, so MicroPython's own multi-instance Bluetooth tests
run against the emulator (hil/conformance.py) with two instances joined here.

Each instance connects over TCP on the loopback and is one device with an address. The
radio carries advertising to scanners (at the advertiser's interval; ADV_IND when
connectable, ADV_SCAN_IND when not, scan responses to active scans), connections
(peripheral stops advertising once connected; a connection attempt waits for the
advertiser until its timeout), and every GATT procedure against the peer's attribute
table (hil/gatt.py, the same model the emulated armband uses): discovery, reads (the
server's stack asks its IRQ handler first: _IRQ_GATTS_READ_REQUEST; the value and the
read's end reach the client as one BURST, as NimBLE raises both from one callback),
writes (values cut at the MTU; CCCDs kept here, per link, as the server's stack keeps
them; the write response only after the server's IRQ handler has had the write, at the
next connection event, as on NimBLE, whose access callback runs before the response),
notifications and indications (confirmed a hop later: _IRQ_GATTS_INDICATE_DONE),
gatts_write's updates to subscribed clients, the MTU exchange (the smaller of the two
preferred MTUs) and pairing (Just Works: encrypted, not authenticated; bonded if both
sides bond). Not modelled: L2CAP channels, passkeys, stored secrets, connection
parameter updates.
"""

from __future__ import annotations

import heapq
import itertools
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hil import gatt
from hil.gatt import INDICATE, READ, CharDef, Descriptor, ServiceDef, uuid16

# IRQ events (MicroPython's numbers)
CENTRAL_CONNECT, CENTRAL_DISCONNECT, GATTS_WRITE, GATTS_READ_REQUEST = 1, 2, 3, 4
SCAN_RESULT, SCAN_DONE, PERIPHERAL_CONNECT, PERIPHERAL_DISCONNECT = 5, 6, 7, 8
SERVICE_RESULT, SERVICE_DONE, CHAR_RESULT, CHAR_DONE = 9, 10, 11, 12
DSC_RESULT, DSC_DONE, READ_RESULT, READ_DONE, WRITE_DONE = 13, 14, 15, 16, 17
NOTIFY_EV, INDICATE_EV, INDICATE_DONE, MTU_EXCHANGED, ENCRYPTION_UPDATE = 18, 19, 20, 21, 28
# Not an IRQ: several events the device's stack raises from one callback (NimBLE's
# ble_gattc_attr_read_cb: READ_RESULT then READ_DONE), in one message that the device's
# link (hil/mp/radiolink.py) dispatches back to back: payload (u8 event, u16 length,
# payload) per event. Sent apart, the device's main program could run between them.
BURST = 0xFF
# requests (hil/mp/bluetooth.py)
(OP_MTU, OP_ACTIVE, OP_SCAN, OP_SCAN_STOP, OP_CONNECT, OP_DISCONNECT, OP_DISC_SVC,
 OP_DISC_CHR, OP_DISC_DSC, OP_READ, OP_WRITE, OP_GATTS_REGISTER, OP_ADVERTISE,
 OP_GATTS_NOTIFY, OP_CONFIG, OP_GATTS_INDICATE, OP_GATTS_UPDATE, OP_READ_REPLY,
 OP_PAIR, OP_WRITE_TAKEN) = range(20)
# OP_WRITE_TAKEN: hil/mp/radiolink.py, once the server's IRQ handler has had a GATTS_WRITE

HOP_S = 0.004  # the air's own delay (advertising, connection set-up)
INTERVAL_S = 0.030  # a link's connection interval when the central asks for none
# (NimBLE's initial 30-50 ms): every ATT exchange, notification and indication waits for
# a connection event, and a disconnection (LL_TERMINATE_IND, acknowledged at a later
# event) reaches both hosts two intervals after it was asked for
NO_IO = 3  # _IO_CAPABILITY_NO_INPUT_OUTPUT
E_INVALID_HANDLE, E_READ_NOT_PERMITTED, E_WRITE_NOT_PERMITTED = 0x01, 0x02, 0x03
E_INSUFFICIENT_ENCRYPTION = 0x0F


def stack_services() -> list[ServiceDef]:
    """What NimBLE registers before the application's services (hil/mp/bluetooth.py
    numbers handles past them): GAP with device name and appearance, GATT with service
    changed."""
    return [ServiceDef(uuid16(0x1800), [CharDef(uuid16(0x2A00), READ),
                                        CharDef(uuid16(0x2A01), READ)]),
            ServiceDef(uuid16(0x1801), [CharDef(uuid16(0x2A05), INDICATE)])]


@dataclass
class Device:
    sock: socket.socket
    addr: bytes
    addr_type: int = 0
    active: bool = False
    mtu: int = 256
    bond: bool = False
    mitm: bool = False
    io: int = NO_IO
    adv: tuple[float, bool, bytes, bytes] | None = None  # interval s, connectable, data, resp
    scan_until: float | None = None
    scan_active: bool = False
    db: gatt.Database = field(default_factory=lambda: gatt.Database(stack_services()))
    inbuf: bytearray = field(default_factory=bytearray)
    next_conn: int = 1


@dataclass
class Link:
    central: Device
    peripheral: Device
    conns: dict[int, int]  # id(device) -> that side's conn handle
    interval: float = INTERVAL_S
    mtu: int = 23
    encrypted: bool = False
    cccd: dict[tuple[int, int], int] = field(default_factory=dict)  # (server id, handle)
    reads: list[tuple[Device, int]] = field(default_factory=list)  # client, handle
    # every GATTS_WRITE handed to a server and not yet taken by its stack, in order: the
    # client, its conn handle, the handle, and whether the client waits for the response
    writes: list[tuple[Device, int, int, bool]] = field(default_factory=list)
    anchor: float = field(default_factory=time.monotonic)  # its first connection event

    def next_event(self, after: float) -> float:
        """The first connection event later than `after` (monotonic time)."""
        k = int((after - self.anchor) // self.interval) + 1
        return self.anchor + max(k, 0) * self.interval

    def peer(self, d: Device) -> Device:
        return self.peripheral if d is self.central else self.central

    def conn(self, d: Device) -> int:
        return self.conns[id(d)]


class Radio:
    """The air between the instances: a thread that owns all state. `address` is where
    instances connect (ORTHO_RADIO)."""

    def __init__(self) -> None:
        self._listen = socket.socket()
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind(("127.0.0.1", 0))
        self._listen.listen(8)
        host, port = self._listen.getsockname()
        self.address = f"{host}:{port}"
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ)
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._devices: dict[int, Device] = {}  # fd -> device
        self._links: list[Link] = []
        # who, address, its type, until when, the connection interval asked for (us)
        self._connecting: list[tuple[Device, bytes, int, float, int]] = []
        self._serial = itertools.count(1)
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Radio:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for d in list(self._devices.values()):
            d.sock.close()
        self._listen.close()

    # the loop ------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            wait = 0.05
            if self._timers:
                wait = max(0.0, min(wait, self._timers[0][0] - time.monotonic()))
            for key, _ in self._sel.select(wait):
                if key.fileobj is self._listen:
                    self._accept()
                else:
                    self._receive(key.fileobj)  # type: ignore[arg-type]
            now = time.monotonic()
            while self._timers and self._timers[0][0] <= now:
                _, _, fn = heapq.heappop(self._timers)
                fn()

    def _later(self, delay: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self._timers, (time.monotonic() + delay, next(self._seq), fn))

    def _accept(self) -> None:
        s, _ = self._listen.accept()
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        d = Device(s, bytes((0x02, 0, 0, 0, 0, next(self._serial))))
        self._devices[s.fileno()] = d
        self._sel.register(s, selectors.EVENT_READ)
        s.sendall(bytes((d.addr_type,)) + d.addr)

    def _receive(self, s: socket.socket) -> None:
        d = self._devices[s.fileno()]
        try:
            chunk = s.recv(65536)
        except OSError:
            chunk = b""
        if not chunk:  # the instance ended: its links end with it
            self._sel.unregister(s)
            del self._devices[s.fileno()]
            s.close()
            self._deactivate(d)
            return
        d.inbuf += chunk
        while len(d.inbuf) >= 3:
            op, n = struct.unpack_from("<BH", d.inbuf)
            if len(d.inbuf) < 3 + n:
                break
            payload = bytes(d.inbuf[3:3 + n])
            del d.inbuf[:3 + n]
            self._request(d, op, payload)

    def _send(self, d: Device, code: int, payload: bytes, delay: float = HOP_S) -> None:
        def go() -> None:
            if d.sock.fileno() < 0:
                return
            t = round((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
            try:
                d.sock.sendall(struct.pack("<IBH", t, code, len(payload)) + payload)
            except OSError:
                pass
        self._later(delay, go)

    def _send_burst(self, d: Device, events: list[tuple[int, bytes]], delay: float) -> None:
        """Events d's stack raises from one callback, so one after the other with nothing
        of the device's main program between them (BURST); a single one goes as itself."""
        if len(events) == 1:
            self._send(d, *events[0], delay)
            return
        self._send(d, BURST, b"".join(struct.pack("<BH", code, len(p)) + p
                                      for code, p in events), delay)

    # requests --------------------------------------------------------------------------

    def _request(self, d: Device, op: int, p: bytes) -> None:
        if op == OP_ACTIVE:
            d.active = p[:1] == b"\x01"
            if not d.active:
                self._deactivate(d)
        elif op == OP_CONFIG:
            d.mtu, bond, mitm, d.io, _secure = struct.unpack_from("<HBBBB", p)
            d.bond, d.mitm = bool(bond), bool(mitm)
        elif op == OP_ADVERTISE:
            interval, connectable, n = struct.unpack_from("<iBB", p)
            d.adv = None if interval < 0 else (max(interval, 20_000) / 1e6, bool(connectable),
                                               p[6:6 + n], p[6 + n:])
            if d.adv is not None:
                self._advertise(d)
                self._try_connects()
        elif op == OP_SCAN:
            duration_ms, active = struct.unpack_from("<iB", p)
            d.scan_until = time.monotonic() + duration_ms / 1000 if duration_ms > 0 else None
            d.scan_active = bool(active)
            if duration_ms > 0:
                self._later(duration_ms / 1000, lambda: self._scan_end(d))
        elif op == OP_SCAN_STOP:
            if d.scan_until is not None:
                d.scan_until = None
                self._send(d, SCAN_DONE, b"")
        elif op == OP_CONNECT:
            addr_type, timeout_ms, _ci_min, ci_max = struct.unpack_from("<BIII", p)
            self._connecting.append((d, p[13:19], addr_type,
                                     time.monotonic() + timeout_ms / 1000, ci_max))
            self._try_connects()
            self._later(timeout_ms / 1000 + 0.001, self._connect_timeouts)
        elif op == OP_DISCONNECT:
            link = self._link(d, struct.unpack_from("<H", p)[0])
            if link is not None:
                self._end(link)
        elif op == OP_GATTS_REGISTER:
            d.db = _database(p)
        elif op == OP_READ_REPLY:
            self._read_reply(d, p)
        elif op == OP_WRITE_TAKEN:
            self._write_taken(d, p)
        elif op in (OP_GATTS_NOTIFY, OP_GATTS_INDICATE):
            conn, handle = struct.unpack_from("<HH", p)
            link = self._link(d, conn)
            if link is not None:
                self._push(link, d, handle, p[4:], op == OP_GATTS_INDICATE)
        elif op == OP_GATTS_UPDATE:
            (handle,) = struct.unpack_from("<H", p)
            c = d.db.chars.get(handle)
            for link in [lk for lk in self._links if d in (lk.central, lk.peripheral)]:
                bits = link.cccd.get((id(d), c.cccd), 0) if c and c.cccd else 0
                if bits & 1:
                    self._push(link, d, handle, p[2:], False)
                elif bits & 2:
                    self._push(link, d, handle, p[2:], True)
        else:
            self._client(d, op, p)

    def _client(self, d: Device, op: int, p: bytes) -> None:
        (conn,) = struct.unpack_from("<H", p)
        link = self._link(d, conn)
        if link is None:
            return
        server = link.peer(d)
        db = server.db
        ci = link.interval
        at = ci
        if op == OP_DISC_SVC:
            for start, end, u in db.discover_services(p[2:] or None):
                self._send(d, SERVICE_RESULT, struct.pack("<HHH", conn, start, end) + u, at)
                at += ci
            self._send(d, SERVICE_DONE, struct.pack("<HH", conn, 0), at)
        elif op == OP_DISC_CHR:
            _, start, end = struct.unpack_from("<HHH", p)
            for last, value, props, u in db.discover_characteristics(start, end, p[6:] or None):
                self._send(d, CHAR_RESULT, struct.pack("<HHHB", conn, last, value, props) + u, at)
                at += ci
            self._send(d, CHAR_DONE, struct.pack("<HH", conn, 0), at)
        elif op == OP_DISC_DSC:
            _, start, end = struct.unpack_from("<HHH", p)
            for h, u in db.discover_descriptors(start, end):
                self._send(d, DSC_RESULT, struct.pack("<HH", conn, h) + u, at)
                at += ci
            self._send(d, DSC_DONE, struct.pack("<HH", conn, 0), at)
        elif op == OP_READ:
            self._read(link, d, struct.unpack_from("<H", p, 2)[0])
        elif op == OP_WRITE:
            _, handle, mode = struct.unpack_from("<HHB", p)
            self._write(link, d, handle, mode, p[5:5 + link.mtu - 3])
        elif op == OP_MTU:
            link.mtu = max(23, min(struct.unpack_from("<H", p, 2)[0], server.mtu))
            for side in (d, server):
                self._send(side, MTU_EXCHANGED, struct.pack("<HH", link.conn(side), link.mtu), ci)
        elif op == OP_PAIR:
            link.encrypted = True
            authenticated = d.mitm and server.mitm and NO_IO not in (d.io, server.io)
            bonded = d.bond and server.bond
            for side in (d, server):
                self._send(side, ENCRYPTION_UPDATE, struct.pack(
                    "<HBBBB", link.conn(side), 1, int(authenticated), int(bonded), 16), 4 * ci)

    def _read(self, link: Link, client: Device, handle: int) -> None:
        server = link.peer(client)
        conn = link.conn(client)
        a = server.db.attrs.get(handle)
        status = 0
        events: list[tuple[int, bytes]] = []  # NimBLE's read callback raises them together
        if a is None:
            status = E_INVALID_HANDLE
        elif not a.flags & READ:
            status = E_READ_NOT_PERMITTED
        elif a.flags & gatt.READ_ENCRYPTED and not link.encrypted:
            status = E_INSUFFICIENT_ENCRYPTION
        elif handle in server.db.cccds:
            value = struct.pack("<H", link.cccd.get((id(server), handle), 0))
            events.append((READ_RESULT, struct.pack("<HH", conn, handle) + value))
        elif handle in server.db.chars or a.type not in _DECLARATIONS:
            link.reads.append((client, handle))  # the server's stack answers
            self._send(server, GATTS_READ_REQUEST,
                       struct.pack("<HH", link.conn(server), handle), link.interval / 2)
            return
        else:
            events.append((READ_RESULT, struct.pack("<HH", conn, handle) + a.value))
        events.append((READ_DONE, struct.pack("<HHH", conn, handle, status)))
        self._send_burst(client, events, link.interval)

    def _read_reply(self, server: Device, p: bytes) -> None:
        conn, handle, status = struct.unpack_from("<HHB", p)
        link = self._link(server, conn)
        if link is None:
            return
        for i, (client, h) in enumerate(link.reads):
            if h == handle:
                del link.reads[i]
                c = link.conn(client)
                events = []
                if not status:
                    value = p[5:5 + link.mtu - 1]
                    events.append((READ_RESULT, struct.pack("<HH", c, handle) + value))
                events.append((READ_DONE, struct.pack("<HHH", c, handle, status)))
                self._send_burst(client, events, link.interval / 2)
                return

    def _write(self, link: Link, client: Device, handle: int, mode: int, data: bytes) -> None:
        server = link.peer(client)
        conn = link.conn(client)
        a = server.db.attrs.get(handle)
        status = 0
        if a is None:
            status = E_INVALID_HANDLE
        elif handle in server.db.cccds:
            link.cccd[(id(server), handle)] = int.from_bytes(data[:2].ljust(2, b"\0"), "little")
        elif not a.flags & (gatt.WRITE | gatt.WRITE_NO_RESPONSE):
            status = E_WRITE_NOT_PERMITTED
        elif a.flags & gatt.WRITE_ENCRYPTED and not link.encrypted:
            status = E_INSUFFICIENT_ENCRYPTION
        else:
            # the request reaches the server's stack at the next connection event; its
            # response leaves only once the application has had the write (_write_taken)
            link.writes.append((client, conn, handle, mode == 1))
            self._send(server, GATTS_WRITE, struct.pack("<HH", link.conn(server), handle) + data,
                       link.interval)
            return
        if mode == 1:  # answered by the server's stack itself (a CCCD, or an error)
            self._send(client, WRITE_DONE, struct.pack("<HHH", conn, handle, status),
                       link.interval)

    def _write_taken(self, server: Device, p: bytes) -> None:
        """The server's IRQ handler has returned from a GATTS_WRITE: as NimBLE's access
        callback returns, its stack sends the ATT write response, which reaches the client
        at the next connection event. So a client that writes again on WRITE_DONE never
        lands two writes on a server that has not seen the first, however late the
        server's process runs."""
        conn, handle = struct.unpack_from("<HH", p)
        link = self._link(server, conn)
        if link is None:
            return
        k = next((i for i, w in enumerate(link.writes) if w[2] == handle), None)
        if k is None:
            return
        client, client_conn, h, respond = link.writes.pop(k)
        if respond:
            now = time.monotonic()
            self._send(client, WRITE_DONE, struct.pack("<HHH", client_conn, h, 0),
                       link.next_event(now) - now)

    def _push(self, link: Link, server: Device, handle: int, data: bytes, indicate: bool) -> None:
        client = link.peer(server)
        data = data[:link.mtu - 3]
        self._send(client, INDICATE_EV if indicate else NOTIFY_EV,
                   struct.pack("<HH", link.conn(client), handle) + data, link.interval)
        if indicate:  # the client's stack confirms at the next event
            self._send(server, INDICATE_DONE,
                       struct.pack("<HHH", link.conn(server), handle, 0), 2 * link.interval)

    # GAP -------------------------------------------------------------------------------

    def _advertise(self, d: Device) -> None:
        """One advertising event of d, heard by every scanner, then the next."""
        if d.adv is None or not d.active or d.sock.fileno() < 0:
            return
        interval, connectable, data, resp = d.adv
        now = time.monotonic()
        for s in self._devices.values():
            if s is d or s.scan_until is None or s.scan_until < now:
                continue
            head = d.addr + struct.pack("<BBb", d.addr_type, 0 if connectable else 2, -50)
            self._send(s, SCAN_RESULT, head + data, 0.0)
            if s.scan_active and resp:
                self._send(s, SCAN_RESULT, d.addr + struct.pack("<BBb", d.addr_type, 4, -50)
                           + resp, 0.0)
        adv = d.adv
        self._later(interval, lambda: self._advertise(d) if d.adv is adv else None)

    def _scan_end(self, d: Device) -> None:
        if d.scan_until is not None and d.scan_until <= time.monotonic() + 0.001:
            d.scan_until = None
            self._send(d, SCAN_DONE, b"", 0.0)

    def _try_connects(self) -> None:
        now = time.monotonic()
        for item in list(self._connecting):
            central, addr, addr_type, until, ci_us = item
            target = next((x for x in self._devices.values() if x.addr == addr), None)
            if until < now or target is None or target.adv is None or not target.adv[1]:
                continue
            self._connecting.remove(item)
            target.adv = None  # a connectable advertiser stops once connected
            link = Link(central, target, {id(central): central.next_conn,
                                          id(target): target.next_conn},
                        max(ci_us, 7_500) / 1e6 if ci_us else INTERVAL_S)
            central.next_conn += 1
            target.next_conn += 1
            self._links.append(link)
            self._send(central, PERIPHERAL_CONNECT, struct.pack(
                "<HB", link.conn(central), target.addr_type) + target.addr, 2 * HOP_S)
            self._send(target, CENTRAL_CONNECT, struct.pack(
                "<HB", link.conn(target), central.addr_type) + central.addr, 2 * HOP_S)

    def _connect_timeouts(self) -> None:
        now = time.monotonic()
        for item in list(self._connecting):
            central, addr, addr_type, until, _ = item
            if until <= now:
                self._connecting.remove(item)
                self._send(central, PERIPHERAL_DISCONNECT,
                           struct.pack("<HB", 0xFFFF, addr_type) + addr, 0.0)

    def _link(self, d: Device, conn: int) -> Link | None:
        for link in self._links:
            if id(d) in link.conns and link.conn(d) == conn:
                return link
        return None

    def _end(self, link: Link) -> None:
        self._links.remove(link)
        c, p = link.central, link.peripheral
        self._send(c, PERIPHERAL_DISCONNECT, struct.pack("<HB", link.conn(c), p.addr_type)
                   + p.addr, 2 * link.interval)
        self._send(p, CENTRAL_DISCONNECT, struct.pack("<HB", link.conn(p), c.addr_type)
                   + c.addr, 2 * link.interval)

    def _deactivate(self, d: Device) -> None:
        for link in [lk for lk in self._links if d in (lk.central, lk.peripheral)]:
            self._end(link)
        d.adv = None
        d.scan_until = None
        self._connecting = [c for c in self._connecting if c[0] is not d]


_DECLARATIONS = (uuid16(gatt.PRIMARY_SERVICE), uuid16(gatt.CHARACTERISTIC))


def _database(layout: bytes) -> gatt.Database:
    """The attribute table of a gatts_register_services layout (kind 0 service, 1
    characteristic, 2 descriptor; each with the handle the module gave it, checked)."""
    services: list[ServiceDef] = []
    given: list[tuple[int, int]] = []
    i = 0
    while i < len(layout):
        kind, handle, flags, n = struct.unpack_from("<BHHB", layout, i)
        u = bytes(layout[i + 6:i + 6 + n])
        i += 6 + n
        if kind == 0:
            services.append(ServiceDef(u))
        elif kind == 1:
            services[-1].chars.append(CharDef(u, flags))
        else:
            services[-1].chars[-1].descriptors.append(Descriptor(u, flags))
        given.append((kind, handle))
    db = gatt.Database(stack_services() + services)
    ours = []
    for s in db.services[2:]:
        ours.append((0, s.start))
        for c in s.chars:
            ours.append((1, c.value))
            ours.extend((2, h) for h in c.descriptors)
    if ours != given:
        raise ValueError(f"handles differ: module {given}, radio {ours}")
    return db

