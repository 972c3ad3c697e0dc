"""Message authentication for the host link: HMAC-SHA256 (RFC 2104), truncated to 16
bytes, over the device's boot nonce, the message type, a counter and the message.

The nonce changes at every boot and the device accepts each counter value once, rising,
so a recorded message is worthless both later in the same boot and after a reboot.
"""
import hashlib

from micropython import const

MAC_LEN = const(16)
KEY_LEN = const(32)
NONCE_LEN = const(8)
_BLOCK = const(64)


class Hmac:
    def __init__(self, key):
        if len(key) != KEY_LEN:
            raise ValueError("device secret must be 32 bytes")
        self._ik = bytearray(_BLOCK)
        self._ok = bytearray(_BLOCK)
        for i in range(_BLOCK):
            k = key[i] if i < KEY_LEN else 0
            self._ik[i] = k ^ 0x36
            self._ok[i] = k ^ 0x5C

    def mac(self, *parts):
        h = hashlib.sha256(self._ik)
        for p in parts:
            h.update(p)
        h2 = hashlib.sha256(self._ok)
        h2.update(h.digest())
        return h2.digest()[:MAC_LEN]


def equal(a, b):
    """Compare without an early exit, so timing says nothing about the MAC."""
    if len(a) != len(b):
        return False
    d = 0
    for i in range(len(a)):
        d |= a[i] ^ b[i]
    return d == 0
