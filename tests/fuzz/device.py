"""Fuzz targets that run on the device's own interpreter (and on CPython, for the
checks that the fuzzing itself can fail).

    micropython tests/fuzz/device.py TARGET N SEED

MICROPYPATH holds firmware/, tests/mp/ and tests/fuzz/. Prints one line

    FUZZ <target> n=<N> seed=<SEED> us=<per input> heap=<first>..<max> [counts]

and exits 0, or prints `FAIL <target> seed=<SEED> i=<input> <reason> <input hex>` for
the first finding and exits 1. The documented failures are the decoders' own status
codes and counters; a handler may refuse a message by raising ValueError or OSError
(the link answers NAK malformed), anything else is a finding.

Targets:
- frames: byte streams (noise and mutated frames) into the frame decoder; a good frame
  after each must still decode to its exact body.
- myo: payloads of any length into the IRQ ring and the EMG decoders; each status must
  match the length, values stay in range.
- app_myo: the same payloads through the running App's notify handler and control steps.
- link: messages into the real App over USB and over a BLE link, from a host that holds
  the key and an attacker who does not: genuine messages with fuzzed contents, forgeries
  (random, bit-flipped, wrong key, old nonce, retyped), replays, noise. No forged or
  replayed message may change anything; every genuine one must pass authentication.
"""
import binascii
import gc
import hashlib
import json
import os
import struct
import sys

import mutate
from fakeboard import FakeBoard, cfg, fresh

from core import auth, forest, frames, link, modelpkg, myo
from core.app import MODE_HOST, App
from core.ringbuf import SLOT, PayloadRing

try:
    from time import ticks_diff, ticks_us
except ImportError:  # CPython
    from time import perf_counter_ns

    def ticks_us():
        return perf_counter_ns() // 1000

    def ticks_diff(a, b):
        return a - b

ALLOWED = (ValueError, OSError)  # a handler's documented refusal (-> NAK malformed)
CHECKPOINTS = 10


class Finding(Exception):
    pass


def _heap():
    gc.collect()
    try:
        return gc.mem_alloc()
    except AttributeError:  # CPython: no heap figure
        return 0


class Target:
    """One input per step(i); counts in self.counts."""

    def __init__(self):
        self.counts = {}
        self.input = b""

    def count(self, key):
        self.counts[key] = self.counts.get(key, 0) + 1


# frames --------------------------------------------------------------------------------

class Frames(Target):
    def __init__(self):
        super().__init__()
        self.dec = frames.Decoder()
        self.wire = bytearray(frames.MAX_WIRE + 1)
        self.corpus = []
        for body in (b"\x01\x01", b"\x01\x04" + bytes(22), bytes(range(250)), b"\x00" * 40):
            w = frames.encode(body, len(body), self.wire)
            self.corpus.append(bytes(self.wire[:w]))
        self.good = self.corpus[1]
        self.good_body = b"\x01\x04" + bytes(22)

    def step(self, i):
        if mutate.chance(300):
            data = mutate.noise(mutate.below(300))
        else:
            data = mutate.mutate(mutate.pick(self.corpus), self.corpus, 600)
        self.input = data
        dec = self.dec
        for b in data:
            n = dec.feed(b)
            if n < -1 or n > frames.MAX_BODY:
                raise Finding("decoder returned %d" % n)
            if n >= 0:
                self.count("decoded")
        got = -1
        for b in b"\x00" + self.good:
            got = dec.feed(b)
        if got != len(self.good_body) or bytes(dec.body[:got]) != self.good_body:
            raise Finding("a good frame after the input decoded as %d" % got)


# myo payloads --------------------------------------------------------------------------

def _payload():
    if mutate.chance(200):
        return mutate.noise(mutate.below(300))
    seeds = (myo.encode_raw([1, -2, 3, -4, 5, -6, 7, -8], [127, -128, 0, 0, 9, 9, 9, 9]),
             myo.encode_filtered([100, 200, 300, 400, 500, 600, 700, 65535]))
    return mutate.mutate(mutate.pick(seeds), None, 300)


class Myo(Target):
    def __init__(self):
        super().__init__()
        self.ring = PayloadRing(4)
        self.slot = bytearray(SLOT)
        self.a = [0] * 8
        self.b = [0] * 8

    def step(self, i):
        data = self.input = _payload()
        char = mutate.below(4)
        ring = self.ring
        for _ in range(5):
            ring.put(char, data, i)
        if ring.dropped != 1:
            raise Finding("ring dropped %d of 5 into 4 slots" % ring.dropped)
        ring.dropped = 0
        for _ in range(4):
            n = ring.get(self.slot)
            if n != min(len(data), 255) or ring.char != char:
                raise Finding("ring gave %d bytes of char %d" % (n, ring.char))
            raw = myo.decode_raw(self.slot, n, self.a, self.b)
            fil = myo.decode_filtered(self.slot, n, self.a)
            for status, size in ((raw, myo.RAW_LEN), (fil, 17)):
                want = myo.OK if n == size else (myo.TRUNCATED if n < size else myo.OVERSIZE)
                if status != want:
                    raise Finding("status %d for %d bytes" % (status, n))
            if not raw:
                for v in self.a + self.b:
                    if not -128 <= v <= 127:
                        raise Finding("raw sample %d" % v)
        if ring.get(self.slot) != -1:
            raise Finding("ring not empty after four gets")
        self.count("decoded")


class AppMyo(Target):
    """Payloads through the App's IRQ handler, drained by its control steps."""

    def __init__(self, raw):
        super().__init__()
        self.size = myo.RAW_LEN if raw else 17
        self.board = FuzzBoard(fresh("fuzz_app_myo"))
        self.app = App(self.board, cfg(mode="button", emg_mode=3 if raw else 1))
        self.board.attach(self.app)
        self.app.run(until=self.app.steps + 20)

    def step(self, i):
        data = self.input = _payload()
        before = self.app.bad_payloads
        self.board.handler(mutate.below(4), data)
        self.app.run(until=self.app.steps + 1)
        self.board.usb.take()
        if self.app.bad_payloads - before != (len(data) != self.size):
            raise Finding("a payload of %d bytes counted %d bad" % (
                len(data), self.app.bad_payloads - before))
        if self.board.duty > 0:
            raise Finding("payloads in button mode moved the motor")


# link ----------------------------------------------------------------------------------

CONFIG_KEYS = ("l_open", "l_close", "stream_raw", "mode", "pid_kp", "stroke_mm",
               "host_lease_ms", "emg_timeout_ms", "nope")
TEXTS = (b'{"l_open": 0.6}', b'{"l_close": 0.3, "l_open": 0.7}', b'{"stream_raw": true}',
         b'{"mode": "host"}', b'{"pid_kp": 1e308}', b'{"l_open": [1]}', b'[]', b'{}',
         b'{"stroke_mm": -1}', b'{"emg_timeout_ms": 99999999999999999999}', b'"x"',
         b'{"l_open": NaN}', b'{"\\ud800": 1}')


class Capture:
    """The host's end of one transport: every frame the device writes, decoded."""

    def __init__(self):
        self.dec = frames.Decoder()
        self.bodies = []

    def write(self, data):
        for b in data:
            n = self.dec.feed(b)
            if n >= 0:
                self.bodies.append(bytes(self.dec.body[:n]))
        return len(data)

    def take(self):
        out = [b for b in self.bodies if b[1] != link.TELEMETRY and b[1] != link.LOG_LINE]
        self.bodies = []
        return out


class FuzzBoard(FakeBoard):
    def __init__(self, root):
        super().__init__(root)
        self.usb = Capture()
        self.record = False

    def serial_write(self, data):
        return self.usb.write(data)

    def console(self, line):
        self.lines = [line]  # the newest line only: a million inputs must fit the heap


class Link(Target):
    def __init__(self):
        super().__init__()
        root = fresh("fuzz_link")
        self.key = bytes(range(32))
        with open(root + "/secret.bin", "wb") as f:
            f.write(self.key)
        self.board = FuzzBoard(root)
        self.app = App(self.board, cfg(mode="host"))
        self.app.run(until=self.app.steps + 100)  # tared, load cell trusted
        self.ble_out = Capture()
        self.ble = link.Link("ble", self.ble_out.write, self.app.auth, self.app._on_message,
                             False)  # as App builds it when a host connects over BLE
        handler = self.app.usb._handler
        fuzz = self

        def guarded(ln, typ, body, start, end):
            try:
                handler(ln, typ, body, start, end)
            except Exception as e:
                if not isinstance(e, ALLOWED):
                    fuzz.escaped = e
                raise

        self.app.usb._handler = guarded
        self.ble._handler = guarded
        self.escaped = None
        self.hmac = auth.Hmac(self.key)
        self.counter = 0
        self.nonce = None
        self.old_nonces = []
        self.accepted = []  # genuine bodies, for replays
        self.wire = bytearray(frames.MAX_WIRE + 1)
        self._hello()

    # the host's side -------------------------------------------------------------------

    def _send(self, ln, body):
        self.input = body
        w = frames.encode(body, len(body), self.wire)
        data = bytes(self.wire[:w])
        ln.feed(data, len(data))
        return data

    def _replies(self, ln):
        return (self.board.usb if ln is self.app.usb else self.ble_out).take()

    def _hello(self):
        self._send(self.app.usb, link.body(link.HELLO))
        self._info(self._replies(self.app.usb))

    def _info(self, replies):
        for r in replies:
            if r[1] == link.INFO:
                nonce = r[11:19]
                last = struct.unpack_from("<I", r, 23)[0]
                if nonce != self.nonce:
                    if self.nonce is not None:
                        self.old_nonces = (self.old_nonces + [self.nonce])[-4:]
                    self.nonce = nonce
                    if last != 0:
                        raise Finding("a new nonce with counter %d" % last)
                    self.counter = 0
                elif last != self.counter:
                    raise Finding("INFO says counter %d, host sent %d" % (last, self.counter))

    def _inner(self, typ):
        if typ == link.TENDON:
            seeds = (struct.pack("<H", 500), struct.pack("<HI", 900, 123), b"")
        elif typ == link.MODE:
            seeds = (bytes((MODE_HOST,)), b"\x01", b"\x00", b"")
        elif typ == link.CONFIG_SET:
            seeds = TEXTS
        elif typ == link.PROVISION:
            seeds = (bytes(32), b"")
        else:
            seeds = (b"",)
        inner = mutate.pick(seeds)
        if mutate.chance(600):
            inner = mutate.mutate(inner, TEXTS, 200)
        return inner

    def _state(self):
        a = self.app
        return (a.auth.last, a.auth.hmac, a.mode, a.host_share, a.host_at, a.host_next,
                self.ble.authed, len(self.accepted) and a.lease)

    def _signed(self, typ, inner, counter, hmac=None, nonce=None):
        payload = link.sign(hmac or self.hmac, nonce or self.nonce, typ, counter, inner)
        return link.body(typ, payload)

    def _genuine(self, ln):
        typ = mutate.pick(link.AUTHED + (link.PROVISION,))
        inner = self._inner(typ)
        if typ == link.PROVISION and len(inner) == 32 and not mutate.chance(50):
            inner = inner[:31]  # a new key now and then, not at every other message
        step = 1 if mutate.chance(900) else 1 + mutate.below(1 << 20)
        if mutate.chance(2):
            step = 0xFFFFFFFF - self.counter  # the counter's last value
        counter = self.counter + step
        body = self._signed(typ, inner, counter)
        if typ == link.PROVISION and not ln.usb:  # never over the air, however well signed
            self.count("provision over BLE")
            self._refused(ln, body, (link.R_DENIED,))
            return body
        cfg_before = dict(self.app.cfg)
        self._send(ln, body)
        replies = self._replies(ln)
        acked = [r for r in replies if r[1] == link.ACK and r[2] == typ]
        provisioned = typ == link.PROVISION and acked
        # a new key draws a new nonce: counters start again from 0
        if self.app.auth.last != (0 if provisioned else counter):
            raise Finding("a genuine message (type %02x) failed authentication" % typ)
        self.counter = counter
        self.accepted = (self.accepted + [body])[-32:]
        self.count("genuine")
        if not ln.authed:
            raise Finding("a genuine message did not authenticate its link")
        if provisioned:
            self.key = bytes(inner)
            self.hmac = auth.Hmac(self.key)
            self.count("provisioned")
            self._hello()
        elif typ != link.CONFIG_SET and self.app.cfg != cfg_before:
            raise Finding("type %02x changed the configuration" % typ)
        if self.counter >= link.ROTATE_AT:
            self._hello()
            if self.counter != 0:
                raise Finding("the counter ran out and HELLO kept the nonce")
            self.count("rotated")
        return body

    def _forged(self, ln):
        typ = mutate.pick(link.AUTHED + (link.PROVISION,))
        inner = self._inner(typ)
        counter = self.counter + 1 + mutate.below(1000)
        way = mutate.below(6)
        if way == 0:  # a random MAC
            body = link.body(typ, struct.pack("<I", counter) + inner + mutate.noise(16))
        elif way == 1:  # under another key
            body = self._signed(typ, inner, counter, hmac=auth.Hmac(mutate.noise(32)))
        elif way == 2 and self.old_nonces:  # under a nonce of an earlier boot or key
            body = self._signed(typ, inner, counter, nonce=mutate.pick(self.old_nonces))
        elif way == 3:  # retyped after signing
            other = mutate.pick(link.AUTHED + (link.PROVISION,))
            body = self._signed(typ, inner, counter)
            if other == typ:
                other = link.TENDON if typ != link.TENDON else link.MODE
            body = body[:1] + bytes((other,)) + body[2:]
        else:  # genuine, one or more bits changed after signing
            good = self._signed(typ, inner, counter)
            body = good
            while body == good:
                body = mutate.mutate(good, None, 250)
            if body[:2] != good[:2] and len(body) > 1 and body[1] not in link.AUTHED \
                    and body[1] != link.PROVISION:
                return self._unauthenticated(ln, body)
        self.count("forged")
        self._refused(ln, body, (link.R_UNAUTH, link.R_MALFORMED, link.R_VERSION)
                      + self._no_air(ln, body))
        return body

    @staticmethod
    def _no_air(ln, body):
        """PROVISION over BLE is refused before its MAC is checked."""
        return (link.R_DENIED,) if not ln.usb and body[1:2] == bytes((link.PROVISION,)) \
            else ()

    def _replay(self, ln):
        if not self.accepted:
            return self._forged(ln)
        body = mutate.pick(self.accepted)
        self.count("replayed")
        self._refused(ln, body, (link.R_REPLAY, link.R_UNAUTH) + self._no_air(ln, body))
        return body

    def _refused(self, ln, body, reasons):
        before = self._state()
        cfg_before = dict(self.app.cfg)
        authed = ln.authed
        self._send(ln, body)
        replies = self._replies(ln)
        if self._state() != before or self.app.cfg != cfg_before:
            raise Finding("a forged or replayed message changed the device")
        if ln.authed != authed:
            raise Finding("a forged or replayed message authenticated the link")
        if len(body) < 2:
            if replies:
                raise Finding("a body of %d bytes was answered" % len(body))
            return
        naks = [r for r in replies if r[1] == link.NAK]
        if len(naks) != 1 or naks[0][3] not in reasons:
            raise Finding("a forged or replayed message was answered %r" % (replies,))

    def _unauthenticated(self, ln, body=None):
        if body is None:
            typ = mutate.pick((link.HELLO, link.CONFIG_GET, link.MODEL_INFO, link.LOG_FETCH,
                               link.REPL, 0x00, 0x0C, 0x81, 0x84, 0xFF))
            seeds = {link.CONFIG_GET: [k.encode() for k in CONFIG_KEYS],
                     link.LOG_FETCH: [struct.pack("<IB", 0, 1), struct.pack("<I", 10 ** 9),
                                      b"\xff"]}.get(typ, [b""])
            payload = mutate.pick(seeds)
            if mutate.chance(500):
                payload = mutate.mutate(payload, None, 248)
            body = link.body(typ, payload)
            if mutate.chance(20):
                body = bytes((mutate.below(256),)) + body[1:]  # another protocol version
        before = self._state()
        self._send(ln, body)
        replies = self._replies(ln)
        self.count("unauthenticated")
        if body[1:2] == bytes((link.HELLO,)):
            self._info(replies)
            if not ln.usb and not ln.authed:  # who it is, never the wearer's state
                for r in replies:
                    if r[1] == link.INFO and (r[20] != link.MODE_WITHHELD or r[21:23] != b"\0\0"
                                              or len(r) > 27):
                        raise Finding("the wearer's mode, faults or model to an unproven "
                                      "BLE host")
        after = self._state()
        if after[1:] != before[1:] or after[0] != before[0] and after[0] != 0:
            raise Finding("an unauthenticated message changed the device")
        if not ln.usb and not ln.authed and body[1] in link.PRIVATE and body[0] == 1:
            for r in replies:
                if r[1] in (link.CONFIG, link.MODEL, link.LOG_CHUNK):
                    raise Finding("health data to an unproven BLE host")
        return body

    def _noise(self, ln):
        if mutate.chance(300) or not self.accepted:
            data = mutate.noise(mutate.below(300))
        else:
            body = mutate.pick(self.accepted)  # replays, framed and then mangled
            w = frames.encode(body, len(body), self.wire)
            data = mutate.mutate(bytes(self.wire[:w]), None, 600)
        before = self._state()
        self.input = data
        data += b"\x00"  # the line quiet again: the host's next frame starts clean
        ln.feed(data, len(data))
        self._replies(ln)
        self.count("noise")
        if self._state()[:2] != before[:2]:
            raise Finding("noise changed the device's authentication")
        return data

    def step(self, i):
        ln = self.app.usb if mutate.chance(600) else self.ble
        if not ln.usb and mutate.chance(20):
            ln.authed = False  # the BLE host reconnected: it has to prove the key again
        self.escaped = None
        kind = mutate.below(100)
        if kind < 30:
            self._genuine(ln)
        elif kind < 55:
            self._forged(ln)
        elif kind < 70:
            self._replay(ln)
        elif kind < 90:
            self._unauthenticated(ln)
        else:
            self._noise(ln)
        if self.escaped is not None:
            e = self.escaped
            raise Finding("the handler raised %s: %s" % (type(e).__name__, e))
        if i % 64 == 0:
            self.app.run(until=self.app.steps + 1)


# model packages ------------------------------------------------------------------------

def _read(path):
    with open(path, "rb") as f:
        return f.read()


def _write(path, data):
    with open(path, "wb") as f:
        f.write(data)


class Forest(Target):
    """forest.bin files into the firmware's loader; one that loads must walk safely."""

    def __init__(self):
        super().__init__()
        seeds = os.getenv("FUZZ_SEEDS")
        self.good = _read(seeds + "/package/forest.bin")
        self.path = fresh("fuzz_forest") + "/forest.bin"
        self.x = [0] * 8

    def step(self, i):
        data = self.input = mutate.mutate(self.good, None, 4 * len(self.good))
        _write(self.path, data)
        try:
            f = forest.load(self.path)
        except forest.ForestError:
            self.count("refused")
            return
        self.count("loaded")
        if len(self.x) != f.n_features:  # as modelpkg does: the manifest's count must match
            self.x = [0] * f.n_features
        for _ in range(4):
            for k in range(len(self.x)):
                self.x[k] = mutate.below(65536)
            q = f.permille(self.x)
            p = f.score(self.x)
            if not 0 <= q <= 1000 or not 0.0 <= p[1] <= 1.0:
                raise Finding("a loaded forest gave %r / %r" % (q, p))


class Package(Target):
    """Whole packages into modelpkg.load: manifests, signatures and files, mutated."""

    def __init__(self):
        super().__init__()
        seeds = os.getenv("FUZZ_SEEDS")
        self.root = fresh("fuzz_package")
        _write(self.root + "/secret.bin", _read(seeds + "/secret.bin"))
        self.pkg = self.root + "/package"
        try:
            os.mkdir(self.pkg)
        except OSError:
            pass
        self.seed = {n: _read(seeds + "/package/" + n)
                     for n in ("manifest.json", "manifest.sig", "forest.bin")}
        self.hmac = link.Auth(self.root).hmac
        self.cfg = cfg()["envelope_window"]

    def _sign(self, manifest):
        return modelpkg.signature(self.hmac, manifest).encode()

    def step(self, i):
        files = dict(self.seed)
        way = mutate.below(6)
        signed = True
        floor = 0
        if way == 0:  # the manifest, signed after the change (what a bug in the host makes)
            files["manifest.json"] = mutate.mutate(files["manifest.json"], None, 8000, 3)
        elif way == 1:  # the manifest changed by someone without the key
            files["manifest.json"] = mutate.mutate(files["manifest.json"], None, 8000, 3)
            signed = files["manifest.json"] == self.seed["manifest.json"]
        elif way == 2:  # the signature
            files["manifest.sig"] = mutate.mutate(files["manifest.sig"], None, 80, 2)
            # white space around the hex is not the signature (the device strips it)
            signed = files["manifest.sig"].strip() == self.seed["manifest.sig"].strip()
        elif way == 3:  # the forest, its size and digest updated and signed
            blob = mutate.mutate(files["forest.bin"], None, 2 * len(files["forest.bin"]))
            m = json.loads(files["manifest.json"])
            m["files"]["forest.bin"] = {"bytes": len(blob),
                                        "sha256": hashlib.sha256(blob).digest().hex()}
            files["forest.bin"] = blob
            files["manifest.json"] = json.dumps(m).encode()
        elif way == 4:  # a file nobody listed
            files[mutate.pick(("model.py", "model.mpy", ".x", "forest.bin.py"))] = b"1/0\n"
        else:  # a genuine package older than one this device has already run
            floor = json.loads(files["manifest.json"])["package_counter"] + 1 + mutate.below(9)
        if way in (0, 3):
            files["manifest.sig"] = self._sign(files["manifest.json"])
        for name in os.listdir(self.pkg):
            os.remove(self.pkg + "/" + name)
        for name, data in files.items():
            _write(self.pkg + "/" + name, data)
        try:
            os.remove(self.root + "/" + modelpkg.COUNTER_FILE)
        except OSError:
            pass
        if floor:
            _write(self.root + "/" + modelpkg.COUNTER_FILE, str(floor).encode())
        self.input = files["manifest.json"]
        try:
            modelpkg.load(self.root, myo.EMG_RAW, self.hmac, self.cfg)
        except modelpkg.ModelError as e:
            self.count("refused")
            if not signed and "signature" not in str(e):
                raise Finding("a package changed without the key was refused for %s" % e)
            if floor and "rollback" not in str(e):
                raise Finding("an older package was refused for %s" % e)
            return
        if not signed:
            raise Finding("a package changed without the key loaded")
        if way == 4:
            raise Finding("a package with an unlisted file loaded")
        if floor:
            raise Finding("a package older than the one run before (rollback) loaded")
        self.count("loaded")


TARGETS = {
    "frames": Frames,
    "myo": Myo,
    "app_myo": lambda: AppMyo(raw=False),
    "app_myo_raw": lambda: AppMyo(raw=True),
    "link": Link,
    "forest": Forest,
    "package": Package,
}


def run(name, n, seed):
    mutate.seed(seed)
    target = TARGETS[name]()
    heaps = []
    every = max(1, n // CHECKPOINTS)
    spent = 0
    t0 = ticks_us()
    for i in range(n):
        target.input = b""
        try:
            target.step(i)
        except Finding as e:
            print("FAIL %s seed=%d i=%d %s %s" % (name, seed, i, e, _hex(target.input)))
            return 1
        except Exception as e:
            print("FAIL %s seed=%d i=%d uncaught %s: %s %s" % (
                name, seed, i, type(e).__name__, e, _hex(target.input)))
            if hasattr(sys, "print_exception"):
                sys.print_exception(e)
            return 1
        if i % every == every - 1:
            heaps.append(_heap())
            t1 = ticks_us()  # summed per checkpoint: ticks_diff is valid for 2^29 us only
            spent += ticks_diff(t1, t0)
            t0 = t1
    us = (spent + ticks_diff(ticks_us(), t0)) / max(n, 1)
    counts = " ".join("%s=%d" % kv for kv in sorted(target.counts.items()))
    print("FUZZ %s n=%d seed=%d us=%.1f heap=%d..%d %s" % (
        name, n, seed, us, heaps[0] if heaps else 0, max(heaps) if heaps else 0, counts))
    return 0


def _hex(data):
    return binascii.hexlify(bytes(data[:600])).decode()


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in TARGETS:
        print("usage: device.py {%s} N SEED" % ",".join(TARGETS))
        sys.exit(2)
    sys.exit(run(sys.argv[1], int(sys.argv[2]), int(sys.argv[3])))
