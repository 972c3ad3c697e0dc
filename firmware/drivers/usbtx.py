"""USB serial output that never blocks the control loop.

MicroPython's USB CDC write on the ESP32-S3 blocks for up to 500 ms while a host holds
the port open without reading (shared/tinyusb/mp_usbd_cdc.c, MICROPY_HW_USB_CDC_TX_TIMEOUT).
So the control loop never writes the port: `put` copies one whole message into this RAM
ring, or drops it and counts it when the ring is full (telemetry is best effort), and
something else drains it with `take`: a writer thread on the device (it may block; the
GIL is released while it waits), the lockstep sync in the emulator.

One producer, one consumer: each side moves only its own position, so the ring needs no
lock under the GIL. `put` allocates nothing, also where a message wraps the ring's end.
"""


class TxRing:
    def __init__(self, size=4096):
        self.size = size
        self._buf = bytearray(size)
        self._w = 0  # bytes ever put, modulo 2 * size
        self._r = 0  # bytes ever taken, modulo 2 * size
        self.dropped = 0  # messages that did not fit
        self.sent = 0  # bytes taken out

    def used(self):
        return (self._w - self._r) % (2 * self.size)

    # heap-locked in tests/mp/telemetry_cases.py (through core.link.Link.send)
    def put(self, data):
        n = len(data)
        size = self.size
        w = self._w
        if n > size - (w - self._r) % (2 * size):  # used() inline: a call costs more than the copy
            self.dropped += 1
            return 0
        buf = self._buf
        i = w % size
        if i + n <= size:
            buf[i:i + n] = data  # one memcpy, no slice of the source
        else:  # wraps (one message in size / n): byte by byte, as a view of data allocates
            for j in range(n):
                buf[i] = data[j]
                i += 1
                if i == size:
                    i = 0
        self._w = (w + n) % (2 * size)
        return n

    def chunks(self, limit):
        """The oldest min(limit, used) bytes as at most two memoryviews (the ring may wrap),
        for a writer that sends them in place; `drop(n)` after sending."""
        n = self.used()
        if n > limit:
            n = limit
        size = self.size
        mv = memoryview(self._buf)
        i = self._r % size
        if i + n <= size:
            return mv[i:i + n], mv[0:0]
        return mv[i:size], mv[0:n - (size - i)]

    def drop(self, n):
        self._r = (self._r + n) % (2 * self.size)
        self.sent += n

    def take(self, out, limit):
        """Move up to `limit` of the oldest bytes into `out`; returns the count."""
        n = self.used()
        if n > limit:
            n = limit
        if n > len(out):
            n = len(out)
        if n == 0:
            return 0
        size = self.size
        mv = memoryview(self._buf)
        i = self._r % size
        if i + n <= size:
            out[0:n] = mv[i:i + n]
        else:
            first = size - i
            out[0:first] = mv[i:size]
            out[first:n] = mv[0:n - first]
        self._r = (self._r + n) % (2 * size)
        self.sent += n
        return n
