"""Emulated `bluetooth` module for the MicroPython unix port (installed into the emulated
board's flash as bluetooth.mpy; the real port has none).

Same class names, methods, IRQ event numbers and event data as MicroPython's own module
(central role, GATT client), so the firmware's BLE code runs unchanged. Every call is
forwarded as a request over the emulated board's lockstep link to hil/myo.py, whose
emulated armband answers with IRQ events at the times a radio would deliver them.
As on the device, buffers in event data are memoryviews valid only during the IRQ.
"""
import struct

from micropython import const

FLAG_READ = const(0x0002)
FLAG_WRITE_NO_RESPONSE = const(0x0004)
FLAG_WRITE = const(0x0008)
FLAG_NOTIFY = const(0x0010)
FLAG_INDICATE = const(0x0020)

# request opcodes on the link (hil/myo.py decodes the same numbers)
OP_ACTIVE = const(1)
OP_SCAN = const(2)
OP_SCAN_STOP = const(3)
OP_CONNECT = const(4)
OP_DISCONNECT = const(5)
OP_DISC_SVC = const(6)
OP_DISC_CHR = const(7)
OP_DISC_DSC = const(8)
OP_READ = const(9)
OP_WRITE = const(10)
OP_GATTS_REGISTER = const(11)
OP_ADVERTISE = const(12)
OP_GATTS_NOTIFY = const(13)

_link = None  # the emulated board, set by _attach()
_ble = None


def _attach(link):
    global _link
    _link = link


class UUID:
    """16-bit or 128-bit UUID; bytes(uuid) is little-endian, as in MicroPython."""

    def __init__(self, value):
        if isinstance(value, int):
            self._b = struct.pack("<H", value)
        elif isinstance(value, str):
            h = value.replace("-", "")
            if len(h) != 32:
                raise ValueError("invalid UUID")
            b = bytearray(16)
            for i in range(16):
                b[15 - i] = int(h[2 * i:2 * i + 2], 16)
            self._b = bytes(b)
        else:
            b = bytes(value)
            if len(b) not in (2, 16):
                raise ValueError("invalid UUID")
            self._b = b

    def __bytes__(self):
        return self._b

    def __eq__(self, other):
        return isinstance(other, UUID) and self._b == other._b

    def __hash__(self):
        return hash(self._b)

    def __repr__(self):
        if len(self._b) == 2:
            return "UUID(0x%04x)" % struct.unpack("<H", self._b)[0]
        h = "".join("%02x" % self._b[15 - i] for i in range(16))
        return "UUID('%s-%s-%s-%s-%s')" % (h[:8], h[8:12], h[12:16], h[16:20], h[20:])


class BLE:
    def __new__(cls):
        global _ble
        if _ble is None:
            _ble = object.__new__(cls)
            _ble._active = False
            _ble._handler = None
            _ble._config = {"mtu": 23, "gap_name": "orthosis", "bond": False, "mitm": False,
                            "le_secure": False, "io": 3,
                            "mac": (0, b"\x02\x00\x00\x00\x00\x01")}
            _ble._values = {}
            _ble._next_handle = 0x0100
        return _ble

    def __init__(self):
        pass

    def active(self, active=None):
        if active is not None:
            self._active = bool(active)
            _link.radio(OP_ACTIVE, bytes((1 if active else 0,)))
        return self._active

    def config(self, *args, **kw):
        if args:
            return self._config[args[0]]
        for k, v in kw.items():
            self._config[k] = v

    def irq(self, handler):
        self._handler = handler

    def _need_active(self):
        if not self._active:
            raise OSError(19)  # ENODEV, as the real module does when inactive

    def gap_scan(self, duration_ms, interval_us=1280000, window_us=11250, active=False):
        self._need_active()
        if duration_ms is None:
            _link.radio(OP_SCAN_STOP, b"")
        else:
            _link.radio(OP_SCAN, struct.pack("<iB", duration_ms, 1 if active else 0))

    def gap_connect(self, addr_type, addr, scan_duration_ms=2000):
        self._need_active()
        _link.radio(OP_CONNECT, struct.pack("<BI", addr_type, scan_duration_ms) + bytes(addr))

    def gap_disconnect(self, conn_handle):
        self._need_active()
        _link.radio(OP_DISCONNECT, struct.pack("<H", conn_handle))
        return True

    def gattc_discover_services(self, conn_handle, uuid=None):
        self._need_active()
        _link.radio(OP_DISC_SVC, struct.pack("<H", conn_handle))

    def gattc_discover_characteristics(self, conn_handle, start_handle, end_handle, uuid=None):
        self._need_active()
        _link.radio(OP_DISC_CHR, struct.pack("<HHH", conn_handle, start_handle, end_handle))

    def gattc_discover_descriptors(self, conn_handle, start_handle, end_handle):
        self._need_active()
        _link.radio(OP_DISC_DSC, struct.pack("<HHH", conn_handle, start_handle, end_handle))

    def gattc_read(self, conn_handle, value_handle):
        self._need_active()
        _link.radio(OP_READ, struct.pack("<HH", conn_handle, value_handle))

    def gattc_write(self, conn_handle, value_handle, data, mode=0):
        self._need_active()
        _link.radio(OP_WRITE, struct.pack("<HHB", conn_handle, value_handle, mode) + bytes(data))

    # GATT server (peripheral role) -------------------------------------------------------

    def gatts_register_services(self, services):
        """Handles as NimBLE assigns them: service, then each characteristic's declaration
        and value (and a CCCD after notify/indicate values)."""
        self._need_active()
        out = []
        layout = bytearray()
        for _uuid, chars in services:
            self._next_handle += 1  # service declaration
            handles = []
            for cuuid, flags in chars:
                self._next_handle += 2  # declaration + value
                h = self._next_handle
                handles.append(h)
                self._values[h] = b""
                layout += struct.pack("<HH", h, flags) + bytes([len(cuuid._b)]) + cuuid._b
                if flags & (FLAG_NOTIFY | FLAG_INDICATE):
                    self._next_handle += 1  # CCCD
            out.append(tuple(handles))
        _link.radio(OP_GATTS_REGISTER, bytes(layout))
        return tuple(out)

    def gatts_read(self, value_handle):
        return self._values[value_handle]

    def gatts_write(self, value_handle, data, send_update=False):
        self._values[value_handle] = bytes(data)

    def gatts_notify(self, conn_handle, value_handle, data=None):
        self._need_active()
        if data is None:
            data = self._values[value_handle]
        _link.radio(OP_GATTS_NOTIFY, struct.pack("<HH", conn_handle, value_handle) + bytes(data))

    def gap_advertise(self, interval_us, adv_data=None, resp_data=None, connectable=True):
        self._need_active()
        _link.radio(OP_ADVERTISE, struct.pack("<i", -1 if interval_us is None else interval_us)
                    + bytes(adv_data or b""))


def _dispatch(event, buf, n):
    """Called by the emulated board with one encoded IRQ event (layouts in hil/myo.py)."""
    ble = _ble
    if ble is None or ble._handler is None:
        return
    mv = memoryview(buf)[:n]
    if event == 18 or event == 15:  # GATTC_NOTIFY / GATTC_READ_RESULT
        conn, handle = struct.unpack_from("<HH", buf)
        data = (conn, handle, mv[4:])
    elif event == 5:  # SCAN_RESULT
        addr_type, adv_type, rssi = struct.unpack_from("<BBb", buf, 6)
        data = (addr_type, mv[:6], adv_type, rssi, mv[9:])
    elif event in (7, 8):  # PERIPHERAL_CONNECT / DISCONNECT
        conn, addr_type = struct.unpack_from("<HB", buf)
        data = (conn, addr_type, mv[3:9])
    elif event == 9:  # GATTC_SERVICE_RESULT
        conn, start, end = struct.unpack_from("<HHH", buf)
        data = (conn, start, end, UUID(bytes(mv[6:])))
    elif event == 11:  # GATTC_CHARACTERISTIC_RESULT
        conn, end, value, props = struct.unpack_from("<HHHB", buf)
        data = (conn, end, value, props, UUID(bytes(mv[7:])))
    elif event == 13:  # GATTC_DESCRIPTOR_RESULT
        conn, handle = struct.unpack_from("<HH", buf)
        data = (conn, handle, UUID(bytes(mv[4:])))
    elif event in (16, 17):  # GATTC_READ_DONE / WRITE_DONE
        data = struct.unpack_from("<HHH", buf)
    elif event in (10, 12, 14):  # *_DONE with status
        data = struct.unpack_from("<HH", buf)
    elif event == 6:  # SCAN_DONE
        data = ()
    elif event in (1, 2):  # CENTRAL_CONNECT / DISCONNECT
        conn, addr_type = struct.unpack_from("<HB", buf)
        data = (conn, addr_type, mv[3:9])
    elif event == 3:  # GATTS_WRITE: the value lands in the local table first
        conn, handle = struct.unpack_from("<HH", buf)
        ble._values[handle] = bytes(mv[4:])
        data = (conn, handle)
    elif event == 28:  # ENCRYPTION_UPDATE
        data = struct.unpack_from("<HBBBB", buf)
    else:
        data = (bytes(mv),)
    ble._handler(event, data)
