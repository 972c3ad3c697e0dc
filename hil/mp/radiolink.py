"""The emulated `bluetooth` module's link when no emulated board is attached: a
MicroPython instance on the emulated radio (hil/radio.py), as MicroPython's own
multi-instance Bluetooth tests run two boards (hil/conformance.py). Not part of the
firmware image: the instance's MICROPYPATH finds it.

Requests go out over a socket to the radio (ORTHO_RADIO=host:port) in the board link's
framing (u8 op, u16 length, payload); the radio's first 7 bytes are this device's
address (type, 6 bytes). A thread reads the IRQ events (u32 time, u8 event, u16 length,
payload) and runs the IRQ handler on each, as NimBLE's host task runs it on an ESP32:
between the main program's bytecodes, not at a point the program chose. Events the
stack raises from one callback come as one BURST (a read's result and its end) and are
dispatched back to back, with no socket read (which lets the main program run) between
them, as the NimBLE task raises them. After a GATTS_WRITE it tells the radio the handler
has returned: NimBLE answers a write request only once its access callback (and with it
the IRQ) is done.
"""
import _thread
import os
import socket
import struct
import sys
import time

_BUFFERS = 8  # outgoing packets the stack can hold (NimBLE's ACL buffers: an estimate)
_FREE_MS = 2  # one goes out, and its buffer is free again, per this many ms
_GATTS_WRITE = 3  # the IRQ event
_BURST = 0xFF  # hil/radio.py: several events, each (u8 event, u16 length, payload)
_OP_WRITE_TAKEN = 19  # hil/radio.py: the server's stack has handed a write to its handler


class Link:
    """notify_credit: what the stack can still queue (hil/mp/bluetooth.py takes one per
    notification and write without response, and raises ENOMEM at none, as NimBLE does):
    buffers free again as packets leave at the connection events."""

    def __init__(self):
        self._credit = _BUFFERS
        self._t = time.ticks_ms()
        host, port = os.getenv("ORTHO_RADIO").split(":")
        s = socket.socket()
        s.connect(socket.getaddrinfo(host, int(port))[0][-1])
        self._s = s
        self._out = _thread.allocate_lock()  # the main program and the IRQ both send
        hello = self._read(bytearray(7), 7)
        self.mac = (hello[0], bytes(hello[1:7]))
        _thread.start_new_thread(self._pump, ())

    @property
    def notify_credit(self):
        k = time.ticks_diff(time.ticks_ms(), self._t) // _FREE_MS
        if k > 0:
            self._credit = min(_BUFFERS, self._credit + k)
            self._t = time.ticks_add(self._t, k * _FREE_MS)
        return self._credit

    @notify_credit.setter
    def notify_credit(self, value):
        self._credit = value

    def radio(self, op, payload):
        data = struct.pack("<BH", op, len(payload)) + payload
        with self._out:
            sent = 0
            while sent < len(data):
                sent += self._s.send(data[sent:])

    def _read(self, buf, n):
        mv = memoryview(buf)
        got = 0
        while got < n:
            k = self._s.readinto(mv[got:n])
            if not k:
                raise OSError(104)  # the radio went away
            got += k
        return buf

    def _pump(self):
        import bluetooth

        head = bytearray(7)
        body = bytearray(1024)
        while True:
            try:
                self._read(head, 7)
                n = struct.unpack_from("<IBH", head)[2]
                self._read(body, n)
            except OSError:
                return
            if head[4] != _BURST:
                self._irq(bluetooth, head[4], body, n)
                continue
            mv = memoryview(body)
            i = 0
            while i + 3 <= n:
                event, k = struct.unpack_from("<BH", body, i)
                self._irq(bluetooth, event, mv[i + 3:i + 3 + k], k)
                i += 3 + k

    def _irq(self, bluetooth, event, buf, n):
        try:
            bluetooth._dispatch(event, buf, n)
        except Exception as e:  # as the port does: print, and the stack carries on
            sys.print_exception(e)
        if event == _GATTS_WRITE:  # the application has it: the stack may respond
            self.radio(_OP_WRITE_TAKEN, bytes(buf[:4]))  # conn, handle
