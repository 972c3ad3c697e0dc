"""Known answers for what authenticates and frames the host link (core.auth, core.link,
core.frames) and for the small modules every fault path leans on (core.clock, core.faults,
core.config, core.schema, core.atomic): the branches and boundaries no other case took
(issue 14). Under CPython and MicroPython alike."""
import os

from fakeboard import FakeBoard, fresh, raises

from core import atomic, auth, config, faults, frames, link, schema
from core.clock import AGE_MAX, Clock, age
from core.config import DEFAULTS
from core.safety import Safety

KEY = bytes(range(32))


# core.auth --------------------------------------------------------------------------

def test_hmac_is_rfc2104_sha256_truncated_to_16_bytes():
    # computed with CPython's hmac.new(KEY, msg, sha256).hexdigest()[:32]
    h = auth.Hmac(KEY)
    assert h.mac(b"\x01\x02", b"abc").hex() == "6102134be22fc486c70b05c9d0624319"
    assert h.mac(b"\x01\x02abc").hex() == "6102134be22fc486c70b05c9d0624319"  # parts concat
    assert h.mac().hex() == "d38b42096d80f45f826b44a9d5607de7"
    assert len(h.mac(b"x")) == auth.MAC_LEN == 16
    assert (auth.KEY_LEN, auth.NONCE_LEN) == (32, 8)
    raises(ValueError, auth.Hmac, bytes(31))
    raises(ValueError, auth.Hmac, bytes(33))
    raises(ValueError, auth.Hmac, b"")


def test_equal_compares_every_byte_and_the_length():
    a = bytes(range(16))
    assert auth.equal(a, bytes(range(16)))
    assert auth.equal(b"", b"")
    assert not auth.equal(a, a[:15])
    assert not auth.equal(a[:15], a)
    for i in (0, 7, 15):
        for bit in (1, 0x80):
            b = bytearray(a)
            b[i] ^= bit
            assert not auth.equal(a, b), (i, bit)


# core.link: Auth ----------------------------------------------------------------------

class _Log:
    def __init__(self):
        self.lines = []

    def event(self, level, code, text, quiet=False):
        self.lines.append("%s %s %s" % (level, code, text))


def _auth(name):
    a = link.Auth(fresh(name))
    a.provision(KEY)
    a.log = _Log()
    return a


def _signed(a, typ, counter, inner=b""):
    return link.body(typ, link.sign(a.hmac, a.nonce, typ, counter, inner))


def test_the_secret_on_flash_is_the_key_and_a_bad_one_is_no_key():
    root = fresh("secretfile")
    with open(root + "/secret.bin", "wb") as f:
        f.write(KEY)
    a = link.Auth(root)
    assert a.hmac is not None and a.hmac.mac(b"x") == auth.Hmac(KEY).mac(b"x")
    with open(root + "/secret.bin", "wb") as f:
        f.write(KEY[:31])  # a torn or foreign file: not a key
    assert link.Auth(root).hmac is None
    os.remove(root + "/secret.bin")
    assert link.Auth(root).hmac is None


def test_each_counter_is_accepted_once_and_only_rising():
    a = _auth("counters")
    m5 = _signed(a, link.TENDON, 5, b"\x00\x00")
    assert a.check(m5, len(m5)) == (0, 6, len(m5) - 16)
    assert a.last == 5
    again = _signed(a, link.TENDON, 5, b"\x00\x00")  # an equal counter is a replay
    assert a.check(again, len(again))[0] == link.R_REPLAY
    lower = _signed(a, link.TENDON, 4, b"\x00\x00")
    assert a.check(lower, len(lower))[0] == link.R_REPLAY
    assert a.replayed == 2 and a.last == 5
    m6 = _signed(a, link.TENDON, 6, b"\x00\x00")
    assert a.check(m6, len(m6))[0] == 0 and a.last == 6
    assert a.rejected == 2
    assert a.log.lines[-1] == "W AUTH message 04 refused: replayed"


def test_a_mac_over_anything_else_is_refused():
    a = _auth("forgery")
    good = _signed(a, link.TENDON, 10, b"\xe8\x03")
    variants = []
    for i in range(1, len(good)):  # every byte after the version: type, counter, inner, mac
        for bit in (0x01, 0x80):
            b = bytearray(good)
            b[i] ^= bit
            variants.append(bytes(b))
    other_type = link.body(link.MODE, good[2:])  # a TENDON's MAC under MODE
    variants.append(other_type)
    b = bytearray(good)
    b[1] = link.MODE
    variants.append(bytes(b))
    other_nonce = link.body(link.TENDON, link.sign(a.hmac, bytes(8), link.TENDON, 10,
                                                   b"\xe8\x03"))
    variants.append(other_nonce)
    stranger = auth.Hmac(bytes(32))
    variants.append(link.body(link.TENDON, link.sign(stranger, a.nonce, link.TENDON, 10,
                                                     b"\xe8\x03")))
    for v in variants:
        reason = a.check(v, len(v))[0]
        assert reason == link.R_UNAUTH, (v, reason)
    assert a.unauth == len(variants) and a.last == 0  # no counter consumed by a forgery
    assert a.check(good, len(good))[0] == 0  # the genuine one still passes afterwards
    assert a.log.lines[-1] == "W AUTH message 04 refused: bad MAC"


def test_short_and_keyless_messages_are_refused_before_any_mac():
    a = _auth("short")
    short = link.body(link.TENDON, bytes(19))  # 2 + 19: one byte short of counter + MAC
    assert a.check(short, len(short))[0] == link.R_MALFORMED and a.malformed == 1
    assert a.check(b"", 0)[0] == link.R_MALFORMED
    assert a.check(b"\x01", 1)[0] == link.R_MALFORMED and a.malformed == 3
    assert a.log.lines[-1] == "W AUTH message 00 refused: malformed"
    keyless = link.Auth(fresh("keyless"))
    m = link.body(link.TENDON, bytes(20))  # long enough: the key is what is missing
    assert keyless.check(m, len(m))[0] == link.R_NOKEY
    assert keyless.unauth == 1 and keyless.malformed == 0


def test_the_nonce_is_renewed_at_rotate_at_not_before():
    a = _auth("rotateat")
    n0 = a.nonce
    assert len(n0) == auth.NONCE_LEN
    a.last = link.ROTATE_AT - 1
    assert a.hello() == n0 and a.last == link.ROTATE_AT - 1
    assert a.log.lines == []
    a.last = link.ROTATE_AT
    n1 = a.hello()
    assert n1 != n0 and a.last == 0
    assert a.log.lines == ["I AUTH nonce renewed: the counter reached %d" % link.ROTATE_AT]
    assert link.ROTATE_AT == 0x40000000
    a.log = None
    a.last = link.ROTATE_AT + 5
    assert a.hello() != n1  # renewed without a log too


# core.link: Link ------------------------------------------------------------------------

def _decode(wire):
    d = frames.Decoder()
    out = []
    for b in bytes(wire):
        n = d.feed(b)
        if n >= 0:
            out.append(bytes(d.body[:n]))
    return out


def _link(a, usb, handler=None):
    sent = []
    got = []

    def h(ln, typ, body, start, end):
        got.append((typ, bytes(body[start:end])))
        if handler is not None:
            handler()

    ln = link.Link("usb" if usb else "ble", lambda w: sent.extend(_decode(w)), a, h, usb)
    return ln, sent, got


def test_link_refuses_short_foreign_and_unprovisioned_messages():
    a = _auth("linkrefuse")
    ln, sent, got = _link(a, True)
    ln._message(b"\x01", 1)  # shorter than version + type: counted, not answered
    assert a.malformed == 1 and sent == [] and got == []
    ln._message(b"\x02\x01", 2)  # another protocol version
    assert sent == [bytes((1, link.NAK, link.HELLO, link.R_VERSION))] and got == []
    ln._message(link.body(link.HELLO), 2)
    assert got == [(link.HELLO, b"")]
    # a first secret: USB only (maintenance is the service's check), never over BLE
    keyless = link.Auth(fresh("linkprov"))
    ble, bsent, bgot = _link(keyless, False)
    body = link.body(link.PROVISION, KEY)
    ble._message(body, len(body))
    assert bsent == [bytes((1, link.NAK, link.PROVISION, link.R_DENIED))] and bgot == []
    assert keyless.unauth == 1
    usb, usent, ugot = _link(keyless, True)
    usb._message(body, len(body))
    assert ugot == [(link.PROVISION, KEY)] and usent == []
    # once a secret exists, PROVISION must be signed with it, over USB too
    ln2, sent2, got2 = _link(a, True)
    ln2._message(body, len(body))
    assert sent2 == [bytes((1, link.NAK, link.PROVISION, link.R_UNAUTH))] and got2 == []
    signed = _signed(a, link.PROVISION, 1, bytes(32))
    ln2._message(signed, len(signed))
    assert got2 == [(link.PROVISION, bytes(32))]
    # over BLE a signed PROVISION is refused too, before its MAC is looked at (R11-5)
    ble2, bsent2, bgot2 = _link(a, False)
    signed = _signed(a, link.PROVISION, 2, bytes(32))
    ble2._message(signed, len(signed))
    assert bsent2 == [bytes((1, link.NAK, link.PROVISION, link.R_DENIED))] and bgot2 == []
    assert a.last == 1 and not ble2.authed  # the counter was not even read
    # the REPL: a device with a key hands it only to a host that signs for it (R11-4)
    repl = link.body(link.REPL)
    ln2._message(repl, len(repl))
    assert sent2[-1] == bytes((1, link.NAK, link.REPL, link.R_MALFORMED)) and len(got2) == 1
    forged = link.body(link.REPL, link.sign(auth.Hmac(bytes(32)), a.nonce, link.REPL, 5, b""))
    ln2._message(forged, len(forged))
    assert sent2[-1] == bytes((1, link.NAK, link.REPL, link.R_UNAUTH)) and len(got2) == 1
    signed = _signed(a, link.REPL, 5)
    ln2._message(signed, len(signed))
    assert got2[-1] == (link.REPL, b"")
    ble2._message(signed, len(signed))  # never over BLE, signed or not
    assert bsent2[-1] == bytes((1, link.NAK, link.REPL, link.R_DENIED)) and bgot2 == []
    ku, kusent, kugot = _link(keyless, True)  # no key yet: physical presence suffices
    ku._message(repl, len(repl))
    assert kugot == [(link.REPL, b"")]


def test_an_authenticated_message_proves_the_ble_host():
    a = _auth("linkprove")
    ble, sent, got = _link(a, False)
    assert not ble.authed
    bad = bytearray(_signed(a, link.KEEPALIVE, 1))
    bad[-1] ^= 1
    ble._message(bad, len(bad))
    assert not ble.authed and sent == [bytes((1, link.NAK, link.KEEPALIVE, link.R_UNAUTH))]
    m = _signed(a, link.KEEPALIVE, 1)
    ble._message(m, len(m))
    assert ble.authed and got == [(link.KEEPALIVE, b"")]


def test_a_handler_that_raises_is_a_malformed_nak_never_an_escape():
    a = _auth("linkraise")

    def boom():
        raise ValueError("bad payload")

    ln, sent, got = _link(a, True, boom)
    body = link.body(link.HELLO)
    ln._message(body, 2)
    assert sent == [bytes((1, link.NAK, link.HELLO, link.R_MALFORMED))]
    assert a.malformed == 1


def test_send_frames_version_type_payload_and_cuts_at_one_frame():
    a = _auth("linksend")
    ln, sent, _ = _link(a, True)
    ln.send(link.CONFIG, b"abc")
    assert sent[-1] == b"\x01\x82abc"
    big = bytes((i % 251) + 1 for i in range(300))
    ln.send(link.LOG_CHUNK, big)
    assert sent[-1] == b"\x01\x87" + big[:frames.MAX_BODY - 2]
    assert len(sent[-1]) == frames.MAX_BODY == 250
    ln.send(link.LOG_CHUNK, big[:248])
    assert sent[-1] == b"\x01\x87" + big[:248]
    ln.ack(link.MODE)
    ln.nak(link.TENDON, link.R_DENIED)
    assert sent[-2:] == [b"\x01\x83\x05\x00", b"\x01\x84\x04\x06"]
    # periodic types reuse one view of the wire buffer; others make a new one each time
    w1 = ln.send(link.TELEMETRY, bytes(40))
    w2 = ln.send(link.TELEMETRY, bytes(40))
    assert w1 is w2
    w3 = ln.send(link.TELEMETRY, bytes(41))
    assert w3 is not w2 and len(w3) == len(w2) + 1
    r1 = ln.send(link.RAW_EMG, bytes(20))
    assert ln.send(link.RAW_EMG, bytes(20)) is r1
    c1 = ln.send(link.CONFIG, bytes(40))
    assert ln.send(link.CONFIG, bytes(40)) is not c1


def test_feed_delivers_each_frame_of_a_byte_stream():
    a = _auth("linkfeed")
    ln, sent, got = _link(a, True)
    out = bytearray(frames.MAX_WIRE + 1)
    wire = b""
    for body in (link.body(link.HELLO), link.body(link.MODEL_INFO)):
        w = frames.encode(body, len(body), out)
        wire += bytes(out[:w])
    buf = bytearray(wire + b"junk")
    ln.feed(buf, len(wire))  # only n bytes: the junk after them is not fed
    assert got == [(link.HELLO, b""), (link.MODEL_INFO, b"")]
    assert ln.decoder._n == 0


# core.frames --------------------------------------------------------------------------

def test_the_table_crc_is_ccitt_false_without_a_c_or_viper_helper():
    fast, hqx = frames._crc_fast, frames._crc_hqx
    frames._crc_fast = frames._crc_hqx = None
    try:
        assert frames.crc16(b"123456789", 9) == 0x29B1
        assert frames.crc16(b"", 0) == 0xFFFF
        assert frames.crc16(b"123456789", 4) == frames.crc16(b"1234", 4)
        assert frames.crc16(b"56789", 5, frames.crc16(b"1234", 4)) == 0x29B1  # chained
        assert frames.crc16(b"\x00", 1) == 0xE1F0
        assert frames.crc16(b"\xff\xff", 2) == 0x0000
    finally:
        frames._crc_fast, frames._crc_hqx = fast, hqx
    assert frames.crc16(b"\x00", 1) == 0xE1F0 and frames.crc16(b"\xff\xff", 2) == 0x0000
    assert frames.TABLE[1] == 0x1021 and frames.TABLE[128] == 0x9188
    assert frames.TABLE[255] == 0x1EF0


def _wire(body):
    out = bytearray(frames.MAX_WIRE + 1)
    n = frames.encode(body, len(body), out)
    return bytes(out[:n])


def test_encode_without_the_viper_helper_and_its_size_limit():
    fast = frames.encode
    frames.encode = frames._encode
    try:
        assert _wire(b"") == b"\x03\xff\xff\x00"  # CRC 0xFFFF of nothing, one block
        for body in (b"\x11", b"\x00", b"\x00\x00", bytes(range(1, 200)), bytes(250)):
            assert _wire(body) == _wire_ref(body), body
        raises(ValueError, frames.encode, bytes(251), 251, bytearray(300))
    finally:
        frames.encode = fast
    raises(ValueError, frames.encode, bytes(251), 251, bytearray(300))
    assert len(_wire(bytes(range(1, 251)))) == 254  # 250 nonzero: 1 code, 252, delimiter
    assert (frames.MAX_BODY, frames.MAX_WIRE) == (250, 254)


def _wire_ref(body):
    crc = frames.crc16(body, len(body))
    data = bytes(body) + bytes((crc & 0xFF, crc >> 8))
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block = bytearray()
        else:
            block.append(b)
    return bytes(out) + bytes((len(block) + 1,)) + block + b"\x00"


def _feed(d, wire):
    got = []
    for b in wire:
        n = d.feed(b)
        if n >= 0:
            got.append(bytes(d.body[:n]))
    return got


def test_decoder_reasons_for_dropping_a_frame():
    d = frames.Decoder()
    good = _wire(b"\x01\x02hello")
    assert _feed(d, good) == [b"\x01\x02hello"] and (d.frames, d.bad) == (1, 0)
    bad_crc = bytearray(good)
    bad_crc[3] ^= 0x40
    assert _feed(d, bad_crc) == [] and d.bad == 1
    d._raw[:len(bad_crc) - 1] = bad_crc[:-1]
    assert d._unstuff(len(bad_crc) - 1) == -frames.BAD_CRC
    # a code pointing past the frame's end: not COBS
    d._raw[:3] = b"\x05\x01\x01"
    assert d._unstuff(3) == -frames.BAD_COBS
    # a body of one byte and no room for the CRC: empty
    d._raw[:3] = b"\x02\x07\x01"
    assert d._unstuff(2) == -frames.EMPTY
    d._raw[:3] = b"\x03\x07\x08"
    assert d._unstuff(3) == -frames.EMPTY  # two bytes: a CRC with no body
    # 254 nonzero bytes in one block: 252 body bytes, more than one frame may hold
    d._raw[0] = 0xFF
    for i in range(1, 255):
        d._raw[i] = 0x41
    assert d._unstuff(255) == -frames.OVERSIZE
    # the same through feed: counted, and the next frame is read again
    n0 = d.bad
    assert _feed(d, b"\xff" + b"\x41" * 254 + b"\x00") == [] and d.bad == n0 + 1
    assert _feed(d, good) == [b"\x01\x02hello"]


def test_decoder_overflow_idle_delimiters_and_resync():
    d = frames.Decoder()
    assert _feed(d, b"\x00\x00\x00") == [] and (d.frames, d.bad) == (0, 0)
    assert _feed(d, b"\x07" * 255) == [] and not d._overflow  # exactly the buffer
    assert _feed(d, b"\x07") == [] and d._overflow  # one more: the frame is lost
    assert _feed(d, b"\x07" * 10 + b"\x00") == [] and d.bad == 1 and not d._overflow
    good = _wire(b"\x01\x05")
    assert _feed(d, good + good) == [b"\x01\x05", b"\x01\x05"] and d.frames == 2
    assert _feed(d, good[:3] + b"\x00" + good) == [b"\x01\x05"]  # a cut frame resyncs
    assert d.bad == 2


# core.clock, core.faults -------------------------------------------------------------

def test_clock_ignores_time_going_back_and_normalises_uptime():
    c = Clock(1000100)
    assert (c.s, c.us, c.dt) == (1, 100, 0)
    # backwards (a stamp from before the last update): dt 0, the uptime kept; from here
    # on the uptime of tick T is T + 50 us
    assert c.update(1000050) == 0 and c.dt == 0 and (c.s, c.us) == (1, 100)
    assert c.update(1000300) == 250 and (c.s, c.us) == (1, 350)
    assert c.update(2000300) == 1000000 and (c.s, c.us) == (2, 350)
    assert c.update(4999950) == 2999650 and (c.s, c.us) == (5, 0)
    assert c.update(4999950) == 0 and (c.s, c.us) == (5, 0)
    assert c.at(4999950) == (5, 0)
    assert c.at(4999949) == (4, 999999)  # an IRQ stamp just before the update
    assert c.at(3000001) == (3, 51)  # two seconds before
    assert c.at(5999949) == (5, 999999)
    assert c.at(5999950) == (6, 0)  # a log call after it
    assert c.at(7500000) == (7, 500050)
    assert age(0, 5) == 5 and age(AGE_MAX - 6, 5) == AGE_MAX - 1
    assert age(AGE_MAX - 5, 5) == AGE_MAX and age(AGE_MAX, 10 ** 6) == AGE_MAX
    assert AGE_MAX == 0x3FFFFFF



def test_clock_second_boundaries_exactly():
    # the uptime at construction: whole seconds of the tick and the us past them
    for t, want in ((999999, (0, 999999)), (1000000, (1, 0)), (1999999, (1, 999999)),
                    (2000000, (2, 0))):
        c = Clock(t)
        assert (c.s, c.us) == want and c.at(t) == want, t
    # a step that ends one us short of two seconds past the last whole one: s + 1 only
    c = Clock(999999)
    assert c.update(999999 + 999999) == 999999 and (c.s, c.us) == (1, 999998)
    c = Clock(999999)
    assert c.update(999999 + 1000001) == 1000001 and (c.s, c.us) == (2, 0)
    # one tick back is still back: dt 0, never -1
    c = Clock(5000)
    assert c.update(4999) == 0 and c.dt == 0 and (c.s, c.us) == (0, 5000)

def test_fault_masks_are_the_documented_sets():
    safe = (faults.FORCE_HARD | faults.LOADCELL_SILENT | faults.LOADCELL_RANGE | faults.STALL
            | faults.EMG_TIMEOUT | faults.EXCEPTION | faults.CONFIG | faults.LOADCELL_STUCK
            | faults.ENCODER | faults.BUTTON_STUCK | faults.EMG_RATE)
    assert faults.SAFE_MASK == safe  # MODEL, BAD_PAYLOAD, RING_OVERFLOW, OVERRUN,
    # WATCHDOG are recorded only (docs/safety.md)
    assert faults.LATCHED == faults.CONFIG | faults.LOADCELL_STUCK | faults.ENCODER
    assert faults.LOADCELL_BAD == (faults.LOADCELL_SILENT | faults.LOADCELL_RANGE
                                   | faults.LOADCELL_STUCK)
    bits = [b for b, _ in faults.NAMES]
    assert bits == [1 << i for i in range(16)]
    assert faults.name(faults.ENCODER) == "ENCODER" and faults.name(0x8000) == "EMG_RATE"
    assert faults.name(0x0003) == "F0003" and faults.name(0) == "F0000"
    assert faults.names(0) == [] and faults.names(0x0011) == ["FORCE_HARD", "EMG_TIMEOUT"]
    assert faults.names(0xFFFF) == [n for _, n in faults.NAMES]


# core.config, core.schema, core.atomic -------------------------------------------------

def test_config_json_that_is_no_object_is_an_error_and_save_replaces_it():
    root = fresh("cfgarray")
    with open(root + "/config.json", "w") as f:
        f.write("[1, 2]")
    cfg, err = config.load(root)
    assert err == "config.json is not an object" and cfg == DEFAULTS
    config.save(root, {"stroke_mm": 12.5})
    cfg, err = config.load(root)
    assert err == "config.json lacks loadcell_counts_per_n"  # the array was not kept
    config.save(root, {"loadcell_counts_per_n": 20000.0})
    cfg, err = config.load(root)
    assert err is None and cfg["stroke_mm"] == 12.5 and cfg["loadcell_counts_per_n"] == 20000.0
    raises(ValueError, config.save, root, {"stroke_mm": 99.0})
    assert config.load(root)[0]["stroke_mm"] == 12.5
    assert config._join("", "a") == "a" and config._join(".", "a") == "a"
    assert config._join("/r", "a") == "/r/a" and config._join("/r/", "a") == "/r/a"


def test_schema_checks_between_keys_name_the_pair():
    base = dict(DEFAULTS)
    assert schema.cross_check(base) is None
    for changes, why in (
        ({"force_soft_n": 75.0}, "force_soft_n must be below force_hard_n"),
        ({"calib_force_n": 60.0}, "calib_force_n must be below force_soft_n"),
        ({"slack_n": 60.0, "force_soft_n": 60.0}, "slack_n must be below force_soft_n"),
        ({"watchdog_ms": 199}, "watchdog_ms must span at least 20 control periods"),
        ({"release_confirm_ms": 3000}, "release_confirm_ms must be shorter than release_ms"),
    ):
        c = dict(base)
        c.update(changes)
        assert schema.cross_check(c) == why, (changes, schema.cross_check(c))
    c = dict(base)
    c.update(calib_force_n=59.9, slack_n=59.9, watchdog_ms=200, release_confirm_ms=2999,
             force_soft_n=60.0)
    assert schema.cross_check(c) is None  # each just inside


def test_schema_values_by_kind():
    assert schema._check("emg_mode", 1) == (1, None) and schema._check("emg_mode", 3)[1] is None
    assert schema._check("emg_mode", 2)[1] == "must be one of (1, 3)"
    assert schema._check("mode", "host")[1] is None
    assert schema._check("mode", "auto")[1] == "must be one of ('emg', 'button', 'host', " \
                                                 "'monitor')"
    assert schema._check("stroke_mm", 20)[0] == 20.0 and schema._check("stroke_mm", 20)[0] \
        .__class__ is float
    assert schema._check("control_hz", 100.0)[1] == "must be int"
    assert schema._check("actuate", 1)[1] == "must be bool"
    assert schema._check("stroke_mm", 25.0)[1] is None and schema._check("stroke_mm", 5.0)[1] \
        is None
    assert schema._check("stroke_mm", 25.01)[1] == "must be within 5.0..25.0"
    assert schema._check("stroke_mm", 4.99)[1] == "must be within 5.0..25.0"
    for addr in ("", "0123456789ab", "ABCDEF012345"):
        assert schema._check("myo_address", addr) == (addr, None), addr
    for addr in ("0123456789a", "0123456789abc", "0123456789ag", "g123456789ab"):
        assert schema._check("myo_address", addr)[1] == "must be 12 hex digits or empty", addr
    assert schema.missing({"stroke_mm": 1}) == "config.json lacks loadcell_counts_per_n"
    assert schema.missing({"loadcell_counts_per_n": 1}) == "config.json lacks stroke_mm"
    assert schema.missing({"stroke_mm": 1, "loadcell_counts_per_n": 1}) is None
    cfg = dict(DEFAULTS)
    assert schema.merge(cfg, {"nonsense": 1}) == "nonsense: unknown key"
    assert schema.merge(cfg, {"nonsense": 1, "l_open": 500}, True) is None
    assert cfg["l_open"] == 500
    assert schema.merge(cfg, {"l_open": 400, "l_close": 2000}) == \
        "l_close: must be within 0..1000"
    assert cfg["l_open"] == 500  # refused whole
    assert schema.merge(cfg, {"force_soft_n": 75.0}) == \
        "force_soft_n must be below force_hard_n" and cfg["force_soft_n"] == 60.0


def test_atomic_write_refuses_a_flash_that_reads_back_wrong():
    root = fresh("atomicback")
    path = root + "/config.json"
    atomic.write(path, b"old")

    class Liar:
        def __init__(self, p, mode):
            self.f = open(p, mode)
            self.mode = mode

        def write(self, data):
            return self.f.write(data)

        def read(self):
            data = self.f.read()
            return data[:-1] + b"?" if data else data  # the last byte did not stick

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()
            return False

    atomic.open = Liar
    try:
        raises(OSError, atomic.write, path, b"new-value")
    finally:
        del atomic.open
    with open(path, "rb") as f:
        assert f.read() == b"old"
    try:
        os.stat(path + ".new")
        raise AssertionError("the failed write's file was left")
    except OSError:
        pass
    atomic.write(path, b"new")
    with open(path, "rb") as f:
        assert f.read() == b"new"


# core.safety: the two small observers no other case calls --------------------------------

def test_a_tare_of_identical_conversions_latches_a_stuck_cell():
    s = Safety(dict(DEFAULTS), FakeBoard.COUNTS_PER_MM)
    assert s.active == 0
    s.tare_suspect()
    assert s.active == faults.LOADCELL_STUCK and s.safe()
    for _ in range(1000):
        s.check(10000, 0, 0, 0, 0, None, False, False)
    assert s.active & faults.LOADCELL_STUCK  # latched: 10 s later still there


def test_pressed_us_is_the_debounced_hold_time():
    s = Safety(dict(DEFAULTS), FakeBoard.COUNTS_PER_MM)
    assert s.pressed_us() == 0
    for _ in range(3):
        s.check(10000, 0, 0, 0, 0, None, False, True)
    assert s.pressed_us() == 30000
    s.check(10000, 0, 0, 0, 0, None, False, False)
    assert s.pressed_us() == 0


def test_config_merge_drops_the_schema_it_loaded():
    import sys

    was = sys.modules.pop("core.schema", None)
    try:
        c = dict(DEFAULTS)
        assert config.merge(c, {"l_open": 10}) is None and c["l_open"] == 10
        assert "core.schema" not in sys.modules  # its table is not kept in RAM
    finally:
        if was is not None:
            sys.modules["core.schema"] = was
