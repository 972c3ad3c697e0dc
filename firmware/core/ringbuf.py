"""Fixed-slot ring of raw BLE notification payloads.

The BLE IRQ handler only copies bytes in (put); the control task takes them out (get)
and decodes. Nothing here allocates after construction. When full, the oldest payload
is overwritten and counted: fresh EMG matters more than stale EMG.
"""
from array import array

from micropython import const

SLOT = const(24)  # longest Myo EMG payload is 17 bytes; room to see oversize ones


class PayloadRing:
    def __init__(self, slots=64):
        self._n = slots
        self._buf = bytearray(slots * SLOT)
        self._len = bytearray(slots)  # true payload length, may exceed SLOT (oversize)
        self._char = bytearray(slots)
        self._t = array("l", [0] * slots)
        self._head = 0  # next write
        self._tail = 0  # next read
        self._count = 0
        self.dropped = 0
        self.char = 0
        self.t = 0

    def put(self, char, data, t):
        """IRQ context: copy one payload in. Oversize payloads keep their true length."""
        n = len(data)
        if self._count == self._n:
            self._tail = (self._tail + 1) % self._n
            self._count -= 1
            self.dropped += 1
        i = self._head
        base = i * SLOT
        m = n if n < SLOT else SLOT
        for k in range(m):
            self._buf[base + k] = data[k]
        self._len[i] = n if n < 255 else 255
        self._char[i] = char
        self._t[i] = t
        self._head = (i + 1) % self._n
        self._count += 1

    def __len__(self):
        return self._count

    def get(self, out):
        """Move the oldest payload into `out` (a bytearray of SLOT bytes).

        Returns its length, or -1 when empty; its characteristic and arrival tick are left
        in self.char and self.t (no tuple per payload). A length above SLOT marks an
        oversize payload whose tail was not kept.
        """
        if self._count == 0:
            return -1
        i = self._tail
        base = i * SLOT
        n = self._len[i]
        m = n if n < SLOT else SLOT
        for k in range(m):
            out[k] = self._buf[base + k]
        self.char = self._char[i]
        self.t = self._t[i]
        self._tail = (i + 1) % self._n
        self._count -= 1
        return n
