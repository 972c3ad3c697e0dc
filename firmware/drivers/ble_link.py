"""The host link over BLE: a GATT server with one write (RX) and one notify (TX)
characteristic carrying core.frames bytes, beside the Myo central on the same radio.

Only an encrypted, bonded connection is listened to; bytes written over any other are
dropped and counted. The IRQ handler copies written bytes into a preallocated buffer;
poll() hands them to the link from the control task.
"""
from micropython import const

from drivers.bleutil import le_bytes

_IRQ_CENTRAL_CONNECT = const(1)
_IRQ_CENTRAL_DISCONNECT = const(2)
_IRQ_GATTS_WRITE = const(3)
_IRQ_ENCRYPTION_UPDATE = const(28)
_FLAG_WRITE = const(0x0008)
_FLAG_WRITE_NO_RESPONSE = const(0x0004)
_FLAG_NOTIFY = const(0x0010)
_IO_NO_INPUT_OUTPUT = const(3)
_ADV_INTERVAL_US = const(250000)
_CHUNK = const(20)  # ATT payload at the default MTU of 23

SERVICE_UUID = "0e7f0001-3c4b-4a2a-9c1d-6f7274686f73"
RX_UUID = "0e7f0002-3c4b-4a2a-9c1d-6f7274686f73"
TX_UUID = "0e7f0003-3c4b-4a2a-9c1d-6f7274686f73"


class BleLink:
    def __init__(self, bt, ble, name, log):
        self._ble = ble
        self._log = log
        ble.config(bond=True, le_secure=True, mitm=False, io=_IO_NO_INPUT_OUTPUT)
        svc = (bt.UUID(SERVICE_UUID), (
            (bt.UUID(RX_UUID), _FLAG_WRITE | _FLAG_WRITE_NO_RESPONSE),
            (bt.UUID(TX_UUID), _FLAG_NOTIFY),
        ))
        ((self._rx_h, self._tx_h),) = ble.gatts_register_services((svc,))
        self._adv = _adv_payload(name, le_bytes(SERVICE_UUID))
        self._buf = bytearray(512)
        self._work = bytearray(512)  # what poll() feeds: the IRQ keeps writing _buf
        self._n = 0
        self.conn = -1
        self.secure = False
        self.dropped = 0  # bytes written over a link that was not encrypted and bonded
        self.overflow = 0
        self._flags = 0  # IRQ -> task: 1 connected, 2 disconnected, 4 secured
        self.notify_failed = 0  # frames cut short: the stack had no buffer (best effort)
        self.link = None  # core.link.Link, attached by the app
        self._chunks = []  # the last frame's ATT-sized views, and what they are of
        self._chunked = None
        ble.gap_advertise(_ADV_INTERVAL_US, self._adv)

    def irq(self, event, data):
        """Returns True if the event was this server's."""
        if event == _IRQ_GATTS_WRITE:
            conn, handle = data
            if conn != self.conn or handle != self._rx_h:
                return True
            value = self._ble.gatts_read(handle)
            if not self.secure:
                self.dropped += len(value)
                return True
            n = len(value)
            if self._n + n > len(self._buf):
                self.overflow += n
                return True
            self._buf[self._n:self._n + n] = value
            self._n += n
            return True
        if event == _IRQ_CENTRAL_CONNECT:
            self.conn = data[0]
            self.secure = False
            self._flags |= 1
            return True
        if event == _IRQ_CENTRAL_DISCONNECT:
            if data[0] == self.conn:
                self.conn = -1
                self.secure = False
                self._flags |= 2
            return True
        if event == _IRQ_ENCRYPTION_UPDATE:
            conn, encrypted, authenticated, bonded, key_size = data
            if conn == self.conn:
                self.secure = bool(encrypted and bonded)
                self._flags |= 4
                return True
        return False

    def poll(self):
        f = self._flags
        self._flags = 0
        if f & 1:
            self._log("BLE", "host connected (conn %d), waiting for a bonded link" % self.conn)
        if f & 4:
            self._log("BLE", "link %s" % ("encrypted and bonded" if self.secure
                                          else "not bonded: ignored"))
        if f & 2:
            if self.link is not None:
                self.link.authed = False  # the next host proves the key again
            self._log("BLE", "host disconnected")
            self._ble.gap_advertise(_ADV_INTERVAL_US, self._adv)
        if self._n and self.link is not None:
            n = self._n
            self._work[:n] = memoryview(self._buf)[:n]
            self._n = 0  # no branch since the read: no IRQ can have written in between
            self.link.feed(self._work, n)

    def write(self, data):
        """Link output: notify it to the host in ATT-sized chunks. Best effort: when the
        stack is out of buffers (OSError ENOMEM under load) the rest of the frame is
        dropped and counted; the host's CRC discards the torn frame. Never raises."""
        if self.conn < 0 or not self.secure:
            return 0
        n = len(data)
        chunks = self._chunks
        if data is not self._chunked:  # a memoryview's length never changes
            # a view per chunk allocates: kept for the next frame, which core.link writes
            # from the same view of its buffer (telemetry at 50 Hz); slices of bytes or a
            # bytearray are copies, so only a memoryview's are kept
            chunks = _views(data, n)
            if type(data) is memoryview:
                self._chunks, self._chunked = chunks, data
        try:
            for c in chunks:
                self._ble.gatts_notify(self.conn, self._tx_h, c)
        except OSError:
            self.notify_failed += 1
            return 0
        return n


def _views(data, n):
    # not inline in write: a comprehension there would box `data` in a cell every call
    return [data[i:i + _CHUNK] for i in range(0, n, _CHUNK)]


def _adv_payload(name, service):
    name = name.encode()
    return (bytes((2, 0x01, 0x06)) + bytes((17, 0x07)) + service
            + bytes((len(name) + 1, 0x09)) + name)
