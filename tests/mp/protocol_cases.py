"""core.link's wire contract, under CPython and MicroPython: the message and reason codes
of docs/host-link.md (both ends import this module, so only a pinned number shows a code
that moved: an older host would no longer understand the device), how refusals are
answered, counted and logged, and a send that reuses its buffers."""
from fakeboard import fresh

from core import frames, link

KEY = bytes(range(32))


class _Log:
    def __init__(self):
        self.calls = []

    def event(self, level, code, text, now=None, quiet=False):
        self.calls.append((level, code, text, quiet))


def _auth(name, key=True):
    a = link.Auth(fresh(name))
    if key:
        a.provision(KEY)
    a.log = _Log()
    return a


def _decode(wire):
    d = frames.Decoder()
    out = []
    for b in bytes(wire):
        n = d.feed(b)
        if n >= 0:
            out.append(bytes(d.body[:n]))
    return out


def _link(a, usb):
    sent = []
    got = []
    raw = []

    def h(ln, typ, body, start, end):
        got.append((typ, bytes(body[start:end])))

    def write(w):
        raw.append(bytes(w))
        sent.extend(_decode(w))

    return link.Link("usb" if usb else "ble", write, a, h, usb), sent, got, raw


def test_message_and_reason_codes_are_docs_host_link():
    assert link.VERSION == 1
    assert (link.HELLO, link.CONFIG_GET, link.CONFIG_SET, link.TENDON, link.MODE,
            link.MODEL_INFO, link.LOG_FETCH, link.PROVISION, link.KEEPALIVE, link.AUTH,
            link.REPL) == tuple(range(0x01, 0x0C))
    assert (link.INFO, link.CONFIG, link.ACK, link.NAK, link.TELEMETRY, link.MODEL,
            link.LOG_CHUNK, link.LOG_LINE, link.RAW_EMG) == tuple(range(0x81, 0x8A))
    assert (link.R_VERSION, link.R_MALFORMED, link.R_UNAUTH, link.R_REPLAY, link.R_UNKNOWN,
            link.R_DENIED, link.R_NOKEY, link.R_RANGE) == tuple(range(1, 9))


def test_refusals_are_logged_rate_limited_with_their_type_and_reason():
    a = _auth("proto_log")
    ln, sent, got, _ = _link(a, True)
    ln._message(bytes((1, link.TENDON)), 2)  # two bytes: no counter, no MAC
    assert sent[-1] == bytes((1, link.NAK, link.TENDON, link.R_MALFORMED))
    assert a.log.calls[-1] == ("W", "AUTH", "message 04 refused: malformed", True)
    for reason, word in ((link.R_UNAUTH, "bad MAC"), (link.R_REPLAY, "replayed"),
                         (link.R_RANGE, "range"), (link.R_VERSION, "version")):
        assert a._refuse(reason, link.MODE) == (reason, 0, 0)
        assert a.log.calls[-1] == ("W", "AUTH", "message 05 refused: " + word, True)
    # a refused check names no inner bytes
    body = link.body(link.TENDON, bytes(4 + 2 + 16))
    assert a.check(body, len(body)) == (link.R_UNAUTH, 0, 0)
    assert a.check(body, 21) == (link.R_MALFORMED, 0, 0)


def test_only_version_1_is_read():
    a = _auth("proto_ver")
    ln, sent, got, _ = _link(a, True)
    for v in (0, 2):
        ln._message(bytes((v, link.HELLO)), 2)
        assert sent[-1] == bytes((1, link.NAK, link.HELLO, link.R_VERSION)), v
    assert got == []
    ln._message(bytes((1, link.HELLO)), 2)
    assert got == [(link.HELLO, b"")]


def test_repl_unsigned_reaches_the_handler_only_over_usb_on_a_device_without_a_key():
    # an unknown type and INFO reach the handler (R_UNKNOWN is its answer) on both
    # transports; the REPL only over USB (never over the air, REVIEW11 R11-5), unsigned
    # only while the device has no key (physical presence alone opens nothing else, R11-4)
    for usb in (True, False):
        for key in (True, False):
            a = _auth("proto_repl", key)
            ln, sent, got, _ = _link(a, usb)
            for typ in (link.REPL, 0x20, link.INFO):
                ln._message(bytes((1, typ)), 2)
            if usb and not key:
                assert got == [(link.REPL, b""), (0x20, b""), (link.INFO, b"")]
                assert sent == [] and a.rejected == 0
                continue
            assert got == [(0x20, b""), (link.INFO, b"")], (usb, key)
            reason = link.R_DENIED if not usb else sent[0][3]
            assert sent == [bytes((1, link.NAK, link.REPL, reason))], (usb, key, sent)
            assert reason != 0


def test_a_private_read_from_an_unproven_ble_host_counts_one_refusal():
    a = _auth("proto_priv")
    ln, sent, got, _ = _link(a, False)
    for k, typ in enumerate((link.CONFIG_GET, link.MODEL_INFO, link.LOG_FETCH)):
        ln._message(bytes((1, typ)), 2)
        assert a.unauth == k + 1 and a.rejected == k + 1
        assert sent[-1] == bytes((1, link.NAK, typ, link.R_UNAUTH))
    assert got == []


def test_send_cuts_at_one_frame_and_reuses_its_buffers():
    a = _auth("proto_send")
    ln, sent, got, raw = _link(a, True)
    for n in (248, 249, 252, 253):  # 248 is the most a frame holds after the header
        ln.send(link.LOG_CHUNK, bytes((i % 251) + 1 for i in range(n)))
        assert len(sent[-1]) == 2 + 248, n
    assert len(ln._tx) == frames.MAX_BODY  # one buffer, written in place
    for n in (0, 1, 3, 40, 248):
        ln.send(link.LOG_LINE, bytes(n))
        assert len(ln._tx) == frames.MAX_BODY, n
    # a cached view is used only at its own length: a shorter telemetry after a longer
    long = ln.send(link.TELEMETRY, bytes(41))
    short = ln.send(link.TELEMETRY, bytes(40))
    assert len(short) == len(long) - 1 and raw[-1] == bytes(short)
    assert raw[-1][-1] == 0 and 0 not in raw[-1][:-1]  # one frame, nothing after it
    # only the periodic types (TELEMETRY, RAW_EMG) keep a view; LOG_LINE makes its own
    assert ln.send(link.LOG_LINE, bytes(5)) is not ln.send(link.LOG_LINE, bytes(5))
    assert sorted(ln._views) == [link.TELEMETRY]
