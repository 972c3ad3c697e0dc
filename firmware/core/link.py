"""Host link protocol (USB serial and BLE alike), device and host side share this file.

Frame body (core.frames adds COBS and the CRC):

    u8 version (1) | u8 type | payload

Messages that move the tendon or change the device (CONFIG_SET, TENDON, MODE, KEEPALIVE,
AUTH, and PROVISION once a secret exists) carry

    u32 counter | inner | mac[16],  mac = HMAC(secret, nonce | type | counter | inner)

where nonce is the device's nonce (from INFO). The device accepts each counter once,
rising, across all transports. Anything unauthenticated, replayed or malformed is
answered with NAK, counted, reported in telemetry, logged (rate-limited) in the security
log, and never reaches the tendon.

The nonce is drawn when a host first asks for it (HELLO), once the radio is on and the
ESP32's RNG is truly random, and drawn again when the secret changes and before the
counter could run out: every message recorded under the old one is worthless then.

The first secret can only be provisioned over USB in maintenance mode (the button held at
power-on: physical presence); a new secret needs the current one, and still only over USB:
PROVISION over BLE is refused before its MAC is even checked. The REPL (maintenance mode,
USB) is handed to a host that signs its request with the current secret, or, on a device
that has none yet, to anyone there in person. Over
BLE, nothing but HELLO is answered until the host has proved the key on that connection
(an AUTH message, or any authenticated one): no telemetry, configuration, model or log
goes to a stranger, bonded or not. The USB port is physical access and is trusted for
reading.
"""
import os
import struct

from micropython import const

from core import atomic, auth, frames
from core.config import _join

VERSION = const(1)

HELLO = const(0x01)
CONFIG_GET = const(0x02)
CONFIG_SET = const(0x03)
TENDON = const(0x04)
MODE = const(0x05)
MODEL_INFO = const(0x06)
LOG_FETCH = const(0x07)
PROVISION = const(0x08)
KEEPALIVE = const(0x09)  # renews the host's lease on a host-commanded target
AUTH = const(0x0A)  # the host proves the key: a BLE link then gets telemetry and reads
REPL = const(0x0B)  # maintenance only (physical presence): hand USB to the REPL, mpremote

INFO = const(0x81)
CONFIG = const(0x82)
ACK = const(0x83)
NAK = const(0x84)
TELEMETRY = const(0x85)
MODEL = const(0x86)
LOG_CHUNK = const(0x87)
LOG_LINE = const(0x88)
RAW_EMG = const(0x89)  # u32 t_us + one raw Myo EMG payload, while recording

R_VERSION = const(1)
R_MALFORMED = const(2)
R_UNAUTH = const(3)
R_REPLAY = const(4)
R_UNKNOWN = const(5)
R_DENIED = const(6)
R_NOKEY = const(7)
R_RANGE = const(8)  # a config value outside the schema (the reason goes to the log)

MODE_WITHHELD = const(0xFF)  # INFO's mode to a BLE host that has not proved the key

AUTHED = (CONFIG_SET, TENDON, MODE, KEEPALIVE, AUTH)
PRIVATE = (CONFIG_GET, MODEL_INFO, LOG_FETCH)  # health data: only to a proven host
ROTATE_AT = const(0x40000000)  # a counter this high: a new nonce at the next HELLO
MODEL_INFO_KEYS = ("model_id", "format", "l_open", "l_close", "median_window_s",
                   "n_estimators")  # the manifest fields MODEL answers with (JSON)
SECRET_FILE = "secret.bin"
_HEAD = const(2)
_AUTH_OVERHEAD = const(20)  # u32 counter + auth.MAC_LEN
_MAX_PAYLOAD = frames.MAX_BODY - _HEAD


class Auth:
    """Device-wide authentication state, shared by every transport."""

    def __init__(self, root):
        self._path = _join(root, SECRET_FILE)
        self._nonce = None
        self.last = 0
        self.hmac = None
        self.unauth = 0
        self.replayed = 0
        self.malformed = 0
        self.log = None  # security log (core.log.EventLog), set by the app
        try:
            with open(self._path, "rb") as f:
                key = f.read()
            self.hmac = auth.Hmac(key)
        except (OSError, ValueError):
            pass  # not provisioned: nothing that moves the motor is accepted

    @property
    def nonce(self):
        """Drawn at first use: by then the radio is on and the RNG truly random."""
        if self._nonce is None:
            self.rotate()
        return self._nonce

    def rotate(self):
        """A fresh nonce, counters from 0: every message signed before is worthless."""
        self._nonce = os.urandom(auth.NONCE_LEN)
        self.last = 0

    def hello(self):
        """The nonce a host gets in INFO: a new one when the counter has run far."""
        if self.last >= ROTATE_AT:
            if self.log is not None:
                self.log.event("I", "AUTH", "nonce renewed: the counter reached %d" %
                               self.last)
            self.rotate()
        return self.nonce

    @property
    def rejected(self):
        return self.unauth + self.replayed + self.malformed

    def provision(self, key):
        hmac = auth.Hmac(key)  # validates the length before anything is written
        atomic.write(self._path, bytes(key))  # raises, old key kept, if the flash refuses
        self.hmac = hmac
        self.rotate()  # a recording made under the old key (or the old nonce) is dead

    def _refuse(self, reason, typ):
        if self.log is not None:
            self.log.event("W", "AUTH", "message %02x refused: %s" % (
                typ, ("", "version", "malformed", "bad MAC", "replayed", "unknown",
                      "denied", "no key", "range")[reason]), quiet=True)
        return reason, 0, 0

    def check(self, body, n):
        """Verify an authenticated body; returns (reason, inner_start, inner_end)."""
        typ = body[1] if n > 1 else 0
        if n < _HEAD + _AUTH_OVERHEAD:
            self.malformed += 1
            return self._refuse(R_MALFORMED, typ)
        if self.hmac is None:
            self.unauth += 1
            return self._refuse(R_NOKEY, typ)
        mv = memoryview(body)
        end = n - auth.MAC_LEN
        expect = self.hmac.mac(self.nonce, mv[1:2], mv[_HEAD:end])
        if not auth.equal(expect, mv[end:n]):
            self.unauth += 1
            return self._refuse(R_UNAUTH, typ)
        counter = struct.unpack_from("<I", body, _HEAD)[0]
        if counter <= self.last:
            self.replayed += 1
            return self._refuse(R_REPLAY, typ)
        self.last = counter
        return 0, _HEAD + 4, end


class Link:
    """One transport: bytes in through feed(), frames out through write(buf)."""

    def __init__(self, name, write, auth_state, handler, usb):
        self.name = name
        self._write = write
        self.auth = auth_state
        self._handler = handler  # handler(link, type, body, start, end)
        self.usb = usb
        self.authed = usb  # this transport's host has proved the key (USB: physical access)
        self.decoder = frames.Decoder()
        self._tx = bytearray(frames.MAX_BODY)
        self._tx[0] = VERSION  # every body's first byte: send writes only what follows
        self._wire = bytearray(frames.MAX_WIRE + 1)
        # a view of the wire buffer per periodic message type (a frame's wire length
        # depends only on its body's, one COBS block): their frames make no new object
        self._views = {}

    def feed(self, buf, n):
        dec = self.decoder
        for i in range(n):
            m = dec.feed(buf[i])
            if m >= 0:
                self._message(dec.body, m)

    def _message(self, body, n):
        if n < _HEAD:
            self.auth.malformed += 1
            return
        typ = body[1]
        if body[0] != VERSION:
            self.nak(typ, R_VERSION)
            return
        start, end = _HEAD, n
        if (typ == PROVISION or typ == REPL) and not self.usb:
            # USB only, refused before any MAC is looked at: a new key never travels over
            # the air, however well signed (REVIEW11 R11-5), and no REPL either
            self.auth.unauth += 1
            self.auth._refuse(R_DENIED, typ)
            self.nak(typ, R_DENIED)
            return
        if typ in AUTHED or ((typ == PROVISION or typ == REPL) and self.auth.hmac is not None):
            # once a key exists, PROVISION and the REPL need it too: physical presence
            # alone opens only a device that has none (REVIEW11 R11-4)
            reason, start, end = self.auth.check(body, n)
            if reason:
                self.nak(typ, reason)
                return
            self.authed = True
        elif typ in PRIVATE and not self.authed:
            self.auth.unauth += 1
            self.auth._refuse(R_UNAUTH, typ)
            self.nak(typ, R_UNAUTH)
            return
        try:
            self._handler(self, typ, body, start, end)
        except Exception:
            self.auth.malformed += 1
            self.nak(typ, R_MALFORMED)

    # heap-locked in tests/mp/alloc_cases.py and tests/mp/telemetry_cases.py
    def send(self, typ, payload):
        """Frame and write one message (a payload beyond one frame is cut). Returns the
        wire bytes, valid until the next send: another transport may write them too."""
        n = len(payload)
        if n > _MAX_PAYLOAD:
            n = _MAX_PAYLOAD
            payload = payload[:n]
        tx = self._tx
        tx[1] = typ
        tx[_HEAD:_HEAD + n] = payload
        w = frames.encode(tx, _HEAD + n, self._wire)
        wire = self._views.get(typ)
        if wire is None or len(wire) != w:
            wire = memoryview(self._wire)[:w]
            if typ == TELEMETRY or typ == RAW_EMG:
                self._views[typ] = wire
        self._write(wire)
        return wire

    def nak(self, typ, reason):
        self.send(NAK, bytes((typ, reason)))

    def ack(self, typ):
        self.send(ACK, bytes((typ, 0)))


def sign(hmac, nonce, typ, counter, inner):
    """Host side: the authenticated payload for one message."""
    head = struct.pack("<I", counter) + bytes(inner)
    return head + hmac.mac(nonce, bytes((typ,)), head)


def body(typ, payload=b""):
    return bytes((VERSION, typ)) + bytes(payload)
