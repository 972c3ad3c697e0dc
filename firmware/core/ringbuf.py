"""Fixed-slot ring of raw BLE notification payloads.

The BLE IRQ handler only copies bytes in (put); the control task takes them out (get)
and decodes. Nothing here allocates after construction. The IRQ can run between any two
branches of the control task (NimBLE's task takes the GIL there, hil/ delivers it there),
so each side moves only its own position: put writes the head, get the tail, and the
count changes in one statement each. When full, the new payload is dropped and counted:
overwriting the oldest would move the tail under a get that is copying it.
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

    # heap-locked in tests/mp/alloc_cases.py
    def put(self, char, data, t):
        """IRQ context: copy one payload in. Oversize payloads keep their true length."""
        n = len(data)
        if self._count == self._n:
            self.dropped += 1
            return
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

    # heap-locked in tests/mp/alloc_cases.py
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
