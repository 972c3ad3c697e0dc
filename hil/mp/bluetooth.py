"""Emulated `bluetooth` module for the MicroPython unix port (frozen into the emulator's
interpreter; the real port has none).

Same class names, methods, IRQ event numbers and event data as MicroPython's own module
on NimBLE (central and peripheral roles, GATT client and server), so the firmware's BLE
code runs unchanged; MicroPython's own tests/multi_bluetooth hold it to that
(hil/conformance.py). Every call is forwarded as a request over a link: the emulated
board's lockstep link to hil/ in the rig, whose armband (hil/myo.py) and host adapter
(hil/ble_host.py) answer with IRQ events at the times a radio would deliver them; or,
with no board attached, a socket to the emulated radio between MicroPython instances
(hil/mp/radiolink.py, hil/radio.py). As on the device, buffers in event data are
memoryviews valid only during the IRQ.

What the stack itself keeps stays here, as NimBLE keeps it on the device: the GATT
server's values (the 20-byte default buffers, gatts_set_buffer's size and append mode),
the GAP device name, which connections are up. CCCDs and the link's MTU are the radio's.

On the device this module is C and costs no Python heap; here its classes and state live
in the emulated board's heap (the profile's budget), so it is kept small: private
constants, one request helper, a table for the event layouts.
"""
import struct

from micropython import const

FLAG_READ = const(0x0002)
FLAG_WRITE_NO_RESPONSE = const(0x0004)
FLAG_WRITE = const(0x0008)
FLAG_NOTIFY = const(0x0010)
FLAG_INDICATE = const(0x0020)
FLAG_READ_ENCRYPTED = const(0x0200)
FLAG_READ_AUTHENTICATED = const(0x0400)
FLAG_READ_AUTHORIZED = const(0x0800)
FLAG_WRITE_ENCRYPTED = const(0x1000)
FLAG_WRITE_AUTHENTICATED = const(0x2000)
FLAG_WRITE_AUTHORIZED = const(0x4000)

# request opcodes on the link: below 11 the client role's (the rig hands them to the
# armband), from 11 the server role's and the radio's own (to the host's adapter)
_OP_MTU = const(0)
_OP_ACTIVE = const(1)
_OP_SCAN = const(2)
_OP_SCAN_STOP = const(3)
_OP_CONNECT = const(4)
_OP_DISCONNECT = const(5)
_OP_DISC_SVC = const(6)
_OP_DISC_CHR = const(7)
_OP_DISC_DSC = const(8)
_OP_READ = const(9)
_OP_WRITE = const(10)
_OP_GATTS_REGISTER = const(11)
_OP_ADVERTISE = const(12)
_OP_GATTS_NOTIFY = const(13)
_OP_CONFIG = const(14)
_OP_GATTS_INDICATE = const(15)
_OP_GATTS_UPDATE = const(16)
_OP_READ_REPLY = const(17)
_OP_PAIR = const(18)

_DEFAULT_LEN = const(20)  # MP_BLUETOOTH_DEFAULT_ATTR_LEN: a value's buffer until resized
# (the preferred ATT MTU, 256, is NimBLE's syscfg in MicroPython: config("mtu"))
# The stack's own GAP and GATT services come first (hil/gatt.py numbers the same way):
# 1 GAP, 2-3 device name, 4-5 appearance, 6 GATT, 7-8 service changed, 9 its CCCD
_NAME_H = const(3)
_APPEARANCE_H = const(5)
_FIRST_H = const(10)

_link = None  # the emulated board (or the radio link), set by _attach()
_ble = None


def _attach(link):
    global _link, _span_in, _span_out
    _link = link
    # the emulated board times this module's Python as what it stands for: NimBLE and
    # modbluetooth's C, charged as the device's estimate (hil/cost.py)
    _span_in = getattr(link, "span_in", _no_span)
    _span_out = getattr(link, "span_out", _no_span)


def _no_span(*_):
    pass


def _disable():
    """The handler raised: the port prints it and sets the handler to None."""
    if _ble is not None:
        _ble._handler = None


_span_in = _span_out = _no_span
_REQ_DEVICE_US = const(30)  # a GATT request's C on the ESP32-S3: NimBLE's mbufs, L2CAP, HCI
_IRQ_DEVICE_US = const(10)  # an event's way from NimBLE's task to the Python handler


def _need_active():
    if not _ble._active:
        raise OSError(19)  # ENODEV, as the real module does when inactive


def _req(op, fmt, *args, tail=b""):
    """One radio request: a packed head and the `tail` bytes."""
    _need_active()
    _span_in()
    try:
        _link.radio(op, struct.pack(fmt, *args) + _bytes(tail))
    finally:
        _span_out(_REQ_DEVICE_US)


def _take_buffer():
    _need_active()
    if _link.notify_credit <= 0:
        raise OSError(12)  # ENOMEM: NimBLE has no mbuf left for another packet
    _link.notify_credit -= 1


def _bytes(data):
    return data.encode() if isinstance(data, str) else bytes(data)


class UUID:
    """16-bit or 128-bit UUID; bytes(uuid) is little-endian, as in MicroPython."""

    def __init__(self, value):
        if isinstance(value, int):
            b = struct.pack("<H", value)
        elif isinstance(value, str):
            h = value.replace("-", "")
            if len(h) != 32:
                raise ValueError("invalid UUID")
            b = bytes(reversed(bytes.fromhex(h)))
        else:
            b = bytes(value)
            if len(b) not in (2, 16):
                raise ValueError("invalid UUID")
        self._b = b

    def __bytes__(self):
        return self._b

    def __iter__(self):  # bytes(uuid) here: MicroPython's bytes() iterates, never asks __bytes__
        return iter(self._b)

    def __eq__(self, other):
        return isinstance(other, UUID) and self._b == other._b

    def __hash__(self):
        return hash(self._b)

    def __repr__(self):
        b = self._b
        if len(b) == 2:
            return "UUID(0x%04x)" % (b[0] | b[1] << 8)
        h = bytes(reversed(b)).hex()
        return "UUID('%s-%s-%s-%s-%s')" % (h[:8], h[8:12], h[12:16], h[16:20], h[20:])


class BLE:
    def __new__(cls):
        global _ble
        if _ble is None:
            if _link is None:  # no emulated board: a MicroPython instance on the radio
                import radiolink  # type: ignore[import-not-found]

                _attach(radiolink.Link())
            _ble = ble = object.__new__(cls)
            ble._active = False
            ble._handler = None
            ble._config = {"mtu": 256, "gap_name": b"MPY NIMBLE", "bond": False, "mitm": False,
                           "le_secure": False, "io": 3,
                           "mac": getattr(_link, "mac", (0, b"\x02\x00\x00\x00\x00\x01"))}
            ble._values = {}  # value handle -> bytes (NimBLE's gatts db)
            ble._bufs = {}  # value handle -> (buffer size, append) once not the default
            ble._conns = set()
        return _ble

    def active(self, active=None):
        if active is not None:
            self._active = bool(active)
            _link.radio(_OP_ACTIVE, b"\x01" if active else b"\x00")
            if active:
                self._send_config()
            else:
                self._conns.clear()
        return self._active

    def config(self, *args, **kw):
        if args:
            v = self._config[args[0]]
            return v if args[0] != "gap_name" else bytes(v)
        if "gap_name" in kw:
            kw["gap_name"] = _bytes(kw["gap_name"])
        self._config.update(kw)
        if self._active:
            self._send_config()

    def _send_config(self):
        """What the peer's side of a link needs of this stack's configuration."""
        c = self._config
        _req(_OP_CONFIG, "<HBBBB", c["mtu"], 1 if c["bond"] else 0, 1 if c["mitm"] else 0,
             c["io"], 1 if c["le_secure"] else 0)

    def irq(self, handler):
        self._handler = handler

    # GAP ---------------------------------------------------------------------------------

    def gap_advertise(self, interval_us, adv_data=None, resp_data=None, connectable=True):
        adv = _bytes(adv_data or b"")
        _req(_OP_ADVERTISE, "<iBB", -1 if interval_us is None else interval_us,
             1 if connectable else 0, len(adv), tail=adv + _bytes(resp_data or b""))

    def gap_scan(self, duration_ms, interval_us=1280000, window_us=11250, active=False):
        if duration_ms is None:
            _req(_OP_SCAN_STOP, "")
        else:
            _req(_OP_SCAN, "<iB", duration_ms, 1 if active else 0)

    def gap_connect(self, addr_type, addr, scan_duration_ms=2000, min_conn_interval_us=None,
                    max_conn_interval_us=None):
        _req(_OP_CONNECT, "<BIII", addr_type, scan_duration_ms, min_conn_interval_us or 0,
             max_conn_interval_us or 0, tail=addr)

    def gap_disconnect(self, conn_handle):
        """True if the link was up (the stack then reports its end), False if not."""
        _need_active()
        if conn_handle not in self._conns:
            return False
        _req(_OP_DISCONNECT, "<H", conn_handle)
        return True

    def gap_pair(self, conn_handle):
        _req(_OP_PAIR, "<H", conn_handle)

    # GATT client (central role) ----------------------------------------------------------

    def gattc_discover_services(self, conn_handle, uuid=None):
        _req(_OP_DISC_SVC, "<H", conn_handle, tail=bytes(uuid) if uuid else b"")

    def gattc_discover_characteristics(self, conn_handle, start_handle, end_handle, uuid=None):
        _req(_OP_DISC_CHR, "<HHH", conn_handle, start_handle, end_handle,
             tail=bytes(uuid) if uuid else b"")

    def gattc_discover_descriptors(self, conn_handle, start_handle, end_handle):
        _req(_OP_DISC_DSC, "<HHH", conn_handle, start_handle, end_handle)

    def gattc_read(self, conn_handle, value_handle):
        _req(_OP_READ, "<HH", conn_handle, value_handle)

    def gattc_write(self, conn_handle, value_handle, data, mode=0):
        if not mode:
            _take_buffer()  # a write without response is queued like a notification
        _req(_OP_WRITE, "<HHB", conn_handle, value_handle, mode, tail=data)

    def gattc_exchange_mtu(self, conn_handle):
        _req(_OP_MTU, "<HH", conn_handle, self._config["mtu"])

    # GATT server (peripheral role) -------------------------------------------------------

    def gatts_register_services(self, services):
        """Handles as NimBLE assigns them after its own GAP and GATT services: service,
        then each characteristic's declaration and value, a CCCD after notify/indicate
        values, then its descriptors. Registering again replaces every service."""
        _need_active()
        layout = bytearray()
        out = []
        h = _FIRST_H
        values = {}
        for svc in services:
            u = bytes(svc[0])
            layout += struct.pack("<BHHB", 0, h, 0, len(u)) + u
            h += 1
            handles = []
            for c in svc[1]:
                flags = c[1]
                h += 1  # declaration
                handles.append(h)
                values[h] = b""
                u = bytes(c[0])
                layout += struct.pack("<BHHB", 1, h, flags, len(u)) + u
                h += 2 if flags & (FLAG_NOTIFY | FLAG_INDICATE) else 1  # value (+ CCCD)
                for d in (c[2] if len(c) > 2 else ()):
                    u = bytes(d[0])
                    layout += struct.pack("<BHHB", 2, h, d[1], len(u)) + u
                    handles.append(h)
                    values[h] = b""
                    h += 1
            out.append(tuple(handles))
        _req(_OP_GATTS_REGISTER, "", tail=layout)
        self._values = values
        self._bufs = {}
        return tuple(out)

    def gatts_read(self, value_handle):
        v = self._values[value_handle]
        buf = self._bufs.get(value_handle)
        if buf is not None and buf[1]:
            self._values[value_handle] = b""  # append mode: a read takes what arrived
        return v

    def gatts_write(self, value_handle, data, send_update=False):
        data = _bytes(data)
        if value_handle not in self._values:
            raise OSError(22)  # EINVAL
        self._values[value_handle] = data
        buf = self._bufs.get(value_handle)
        if len(data) > (buf[0] if buf else _DEFAULT_LEN):  # a local write grows the buffer
            self._bufs[value_handle] = (len(data), buf[1] if buf else False)
        if send_update:
            _req(_OP_GATTS_UPDATE, "<H", value_handle, tail=data)
        return len(data)

    def gatts_set_buffer(self, value_handle, length, append=False):
        if value_handle not in self._values:
            raise OSError(22)
        self._bufs[value_handle] = (length, bool(append))
        self._values[value_handle] = b""

    def gatts_notify(self, conn_handle, value_handle, data=None):
        _take_buffer()
        if data is None:
            data = self._values[value_handle]
        _req(_OP_GATTS_NOTIFY, "<HH", conn_handle, value_handle, tail=data)

    def gatts_indicate(self, conn_handle, value_handle, data=None):
        if data is None:
            data = self._values[value_handle]
        _req(_OP_GATTS_INDICATE, "<HH", conn_handle, value_handle, tail=data)

    def _remote_write(self, handle, value):
        """A client's write lands in the value's buffer (cut at its size; appended in
        append mode), as NimBLE's access callback does, before the IRQ."""
        size, append = self._bufs.get(handle, (_DEFAULT_LEN, False))
        old = self._values.get(handle, b"") if append else b""
        self._values[handle] = (old + bytes(value))[:size]

    def _remote_read(self, conn, handle):
        """A client reads: the stack serves its own GAP values; the application's may be
        refused by the IRQ handler (a non-zero return is the ATT error)."""
        status = 0
        if handle == _NAME_H:
            value = bytes(self._config["gap_name"])
        elif handle == _APPEARANCE_H:
            value = b"\x00\x00"
        else:
            r = self._handler(4, (conn, handle)) if self._handler else None
            status = r if isinstance(r, int) and r else 0
            value = self._values.get(handle, b"")
        _req(_OP_READ_REPLY, "<HHB", conn, handle, status, tail=b"" if status else value)


# IRQ event -> (struct layout of its head, what follows the head: 0 nothing, 1 the rest
# as a memoryview, 2 the rest as a UUID, 3 a 6-byte address)
_EVENTS = {
    18: ("<HH", 1), 19: ("<HH", 1), 15: ("<HH", 1),  # NOTIFY, INDICATE, READ_RESULT
    1: ("<HB", 3), 2: ("<HB", 3),  # CENTRAL_CONNECT / DISCONNECT: conn, addr_type, addr
    7: ("<HB", 3), 8: ("<HB", 3),  # PERIPHERAL_CONNECT / DISCONNECT
    9: ("<HHH", 2),  # GATTC_SERVICE_RESULT: conn, start, end, uuid
    11: ("<HHHB", 2),  # GATTC_CHARACTERISTIC_RESULT: conn, end, value, props, uuid
    13: ("<HH", 2),  # GATTC_DESCRIPTOR_RESULT: conn, handle, uuid
    16: ("<HHH", 0), 17: ("<HHH", 0),  # GATTC_READ_DONE / WRITE_DONE: conn, handle, status
    20: ("<HHH", 0),  # GATTS_INDICATE_DONE: conn, handle, status
    10: ("<HH", 0), 12: ("<HH", 0), 14: ("<HH", 0),  # *_DONE: conn, status
    21: ("<HH", 0),  # MTU_EXCHANGED: conn, mtu
    6: ("", 0),  # SCAN_DONE
    28: ("<HBBBB", 0),  # ENCRYPTION_UPDATE: conn, encrypted, authenticated, bonded, key
}


# a notification's handler arguments: the device's modbluetooth builds them on the stack
# over its own event buffer (invoke_irq_handler), so the steady stream of them costs the
# heap nothing, and what a handler keeps of them is overwritten by the next event
_EVENT_DATA = bytearray(48)
_NOTIFY_ARGS = {}  # (length, conn, handle) -> (conn, handle, a view of _EVENT_DATA)


def _dispatch(event, buf, n):
    """Called by the link with one encoded IRQ event (layouts in hil/myo.py)."""
    ble = _ble
    if ble is None:
        return
    if event == 4:  # GATTS_READ_REQUEST: the stack answers, asking the handler first
        ble._remote_read(*struct.unpack_from("<HH", buf))
        return
    _span_in()
    try:
        data = None
        if (event == 18 or event == 19 or event == 15) and buf[1] == 0:
            data = _notify_args(buf, n)
        handler = ble._handler
        if data is None:
            handler, data = _decode(ble, event, buf, n)
    finally:
        _span_out(_IRQ_DEVICE_US)
    if handler is not None:
        handler(event, data)


def _notify_args(buf, n):
    """(conn, value_handle, data) over _EVENT_DATA, made once per length and handle."""
    m = n - 4
    if m > len(_EVENT_DATA):
        return None
    for j in range(m):  # no view of buf: one would be garbage
        _EVENT_DATA[j] = buf[4 + j]
    key = (m << 24) | (buf[0] << 16) | buf[2] | (buf[3] << 8)  # < 2**30: a small int
    args = _NOTIFY_ARGS.get(key)
    if args is None:
        args = _NOTIFY_ARGS[key] = (buf[0], buf[2] | (buf[3] << 8),
                                    memoryview(_EVENT_DATA)[:m])
    return args


def _decode(ble, event, buf, n):
    """The stack's part of one event: its tables updated, and the handler's arguments
    (None: nothing for the handler)."""
    mv = memoryview(buf)[:n]
    if event in (1, 7):
        ble._conns.add(struct.unpack_from("<H", buf)[0])
    elif event in (2, 8):
        ble._conns.discard(struct.unpack_from("<H", buf)[0])
    elif event == 3:  # GATTS_WRITE: conn, handle; the value lands in the local table first
        ble._remote_write(struct.unpack_from("<HH", buf)[1], mv[4:])
    if ble._handler is None:
        return None, None
    if event == 5:  # SCAN_RESULT: addr_type, addr, adv_type, rssi, adv_data
        addr_type, adv_type, rssi = struct.unpack_from("<BBb", buf, 6)
        data = (addr_type, mv[:6], adv_type, rssi, mv[9:])
    elif event == 3:
        data = struct.unpack_from("<HH", buf)
    elif event in _EVENTS:
        fmt, rest = _EVENTS[event]
        data = struct.unpack_from(fmt, buf)
        k = struct.calcsize(fmt)
        if rest == 1:
            data += (mv[k:],)
        elif rest == 2:
            data += (UUID(bytes(mv[k:])),)
        elif rest == 3:
            data += (mv[k:k + 6],)
    else:
        data = (bytes(mv),)
    return ble._handler, data
