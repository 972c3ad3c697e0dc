"""core.service: the answer to each host message once the link let it through (issue 14:
every branch), on a real App over a recording link. Under CPython and MicroPython."""
import json
import struct

from fakeboard import FakeBoard, cfg, fresh

from core import faults, link, service
from core.app import MODE_BUTTON, MODE_HOST, MODE_MAINTENANCE, MODE_MONITOR, App


class _Link:
    def __init__(self, usb=True, auth_state=None):
        self.name = "usb" if usb else "ble"
        self.usb = usb
        self.authed = usb  # as core.link.Link: USB trusted for reading, BLE after AUTH
        self.auth = auth_state
        self.sent = []

    def ack(self, typ):
        self.sent.append(("ack", typ))

    def nak(self, typ, reason):
        self.sent.append(("nak", typ, reason))

    def send(self, typ, payload):
        self.sent.append(("send", typ, bytes(payload)))


def _app(name, mode="button", **kw):
    root = fresh(name)
    with open(root + "/config.json", "w") as f:
        f.write(json.dumps({"stroke_mm": 20.0, "loadcell_counts_per_n": 21894.0}))
    b = FakeBoard(root)
    app = App(b, cfg(mode=mode, **kw))
    return b, app, _Link(True, app.auth)


def _ask(app, ln, typ, payload=b""):
    body = link.body(typ, payload)
    service.handle(app, ln, typ, body, 2, len(body))
    return ln.sent[-1]


def test_hello_reports_version_id_nonce_key_mode_faults_counter_and_model():
    b, app, ln = _app("svchello")
    app.safety.latch(faults.ENCODER)
    app.info |= faults.MODEL
    nonce0 = app.auth.nonce  # drawn at first use (which restarts the counter)
    app.auth.last = 42
    kind, typ, payload = _ask(app, ln, link.HELLO)
    assert (kind, typ) == ("send", link.INFO)
    v, dev, nonce, prov, mode, fl, last = struct.unpack_from("<B8s8sBBHI", payload)
    assert (v, dev, nonce, prov, mode, last) == (1, b.DEVICE_ID, nonce0, 0,
                                                 MODE_BUTTON, 42)
    assert fl == faults.ENCODER | faults.MODEL and payload[25:] == b""
    app.auth.provision(bytes(range(32)))
    app.model = "m7"
    payload = _ask(app, ln, link.HELLO)[2]
    assert payload[17] == 1 and payload[25:] == b"m7"
    # a BLE host that has not proved the key: who the device is, not the wearer (R11-6)
    ble = _Link(False, app.auth)
    payload = _ask(app, ble, link.HELLO)[2]
    assert payload[1:9] == b.DEVICE_ID and payload[17] == 1
    assert payload[18] == link.MODE_WITHHELD and payload[19:21] == b"\0\0"
    assert payload[25:] == b""
    ble.authed = True
    assert _ask(app, ble, link.HELLO)[2][25:] == b"m7"


def test_config_get_answers_one_key_and_refuses_others():
    b, app, ln = _app("svcget")
    assert _ask(app, ln, link.CONFIG_GET, b"stroke_mm") == ("send", link.CONFIG,
                                                            b'{"stroke_mm": 20.0}')
    assert _ask(app, ln, link.CONFIG_GET, b"secret") == ("nak", link.CONFIG_GET,
                                                         link.R_MALFORMED)


def test_config_set_applies_thresholds_now_and_the_rest_at_the_next_boot():
    b, app, ln = _app("svcset")
    from core import intent

    app.intent = intent.Intent(intent.Classifier(lambda x: [0.5, 0.5], 1), 5, 600, 600)
    assert _ask(app, ln, link.CONFIG_SET, b'{"l_open": 700, "l_close": 650}') == \
        ("ack", link.CONFIG_SET)
    th = app.intent.thresholds
    assert (th.l_open, th.l_close) == (700, 650) and app.cfg["l_open"] == 700
    app.log.flush()
    assert b.logged("set l_open,l_close over usb") and not b.logged("at the next boot")
    assert _ask(app, ln, link.CONFIG_SET, b'{"stall_ms": 400}') == ("ack", link.CONFIG_SET)
    app.log.flush()
    assert b.logged("set stall_ms over usb; stall_ms at the next boot")
    with open(b.ROOT + "/config.json") as f:
        saved = json.loads(f.read())
    assert saved["stall_ms"] == 400 and saved["l_open"] == 700
    assert _ask(app, ln, link.CONFIG_SET, b'{"stall_ms": 1}') == ("nak", link.CONFIG_SET,
                                                                  link.R_RANGE)
    assert app.cfg["stall_ms"] == 400
    app.intent = None
    assert _ask(app, ln, link.CONFIG_SET, b'{"stream_raw": true}')[0] == "ack"
    try:
        _ask(app, ln, link.CONFIG_SET, b"[1]")
        raise AssertionError("a list was taken for changes")
    except ValueError as e:
        assert "must be an object" in str(e)


def test_mode_changes_only_to_what_the_device_can_run():
    b, app, ln = _app("svcmode")
    app.lease = 12345
    assert _ask(app, ln, link.MODE, bytes((MODE_HOST,))) == ("ack", link.MODE)
    assert app.mode == MODE_HOST and app.lease == 0
    assert _ask(app, ln, link.MODE, bytes((MODE_MONITOR,))) == ("ack", link.MODE)
    assert app.mode == MODE_MONITOR
    for bad in (bytes((4,)), bytes((0,)), b"", b"\x01\x01"):  # 0: EMG without a model
        assert _ask(app, ln, link.MODE, bad) == ("nak", link.MODE, link.R_DENIED), bad
    assert app.mode == MODE_MONITOR
    app.mode = MODE_MAINTENANCE
    assert _ask(app, ln, link.MODE, bytes((MODE_BUTTON,))) == ("nak", link.MODE,
                                                               link.R_DENIED)


def test_keepalive_renews_and_auth_only_acknowledges():
    b, app, ln = _app("svckeep")
    app.lease = 999
    app._lease_over = True
    assert _ask(app, ln, link.KEEPALIVE) == ("ack", link.KEEPALIVE)
    assert app.lease == 0 and not app._lease_over
    assert _ask(app, ln, link.AUTH) == ("ack", link.AUTH)


def test_repl_only_in_maintenance_and_over_usb():
    b, app, ln = _app("svcrepl")
    assert _ask(app, ln, link.REPL) == ("nak", link.REPL, link.R_DENIED)
    app.mode = MODE_MAINTENANCE
    ble = _Link(False, app.auth)
    assert _ask(app, ble, link.REPL) == ("nak", link.REPL, link.R_DENIED)
    assert not app.repl_requested
    assert _ask(app, ln, link.REPL) == ("ack", link.REPL) and app.repl_requested


def test_tendon_targets_in_host_mode_now_or_at_a_tick():
    b, app, ln = _app("svctendon", mode="host")
    assert app.mode == MODE_HOST
    assert _ask(app, ln, link.TENDON, struct.pack("<H", 500)) == ("ack", link.TENDON)
    assert app.host_share == 500 and app.host_at is None
    assert _ask(app, ln, link.TENDON, struct.pack("<H", 5000))[0] == "ack"
    assert app.host_share == 1000  # clamped to the stroke
    assert _ask(app, ln, link.TENDON, struct.pack("<HI", 300, 777)) == ("ack", link.TENDON)
    assert app.host_at == 777 and app.host_next == 300 and app.host_share == 1000
    for bad in (b"", b"\x01", b"\x01\x02\x03", bytes(7)):
        try:
            _ask(app, ln, link.TENDON, bad)
            raise AssertionError("a %d-byte target was taken" % len(bad))
        except ValueError:
            pass
    app.safety.latch(faults.STALL)
    assert _ask(app, ln, link.TENDON, struct.pack("<H", 500)) == ("nak", link.TENDON,
                                                                  link.R_DENIED)
    b2, app2, ln2 = _app("svctendon2", mode="button")
    assert _ask(app2, ln2, link.TENDON, struct.pack("<H", 500)) == ("nak", link.TENDON,
                                                                    link.R_DENIED)


def test_model_info_without_a_model_is_every_key_empty():
    b, app, ln = _app("svcmodel")
    kind, typ, payload = _ask(app, ln, link.MODEL_INFO)
    assert (kind, typ) == ("send", link.MODEL)
    assert json.loads(payload) == dict.fromkeys(link.MODEL_INFO_KEYS)
    app.manifest = {"model_id": "x"}
    assert json.loads(_ask(app, ln, link.MODEL_INFO)[2]) == {"model_id": "x"}


def test_log_fetch_reads_either_log_in_chunks():
    b, app, ln = _app("svclog")
    app.log.flush()
    with open(b.ROOT + "/events.log", "rb") as f:
        events = f.read()
    kind, typ, payload = _ask(app, ln, link.LOG_FETCH, struct.pack("<I", 0))
    assert (kind, typ) == ("send", link.LOG_CHUNK)
    off, total = struct.unpack_from("<II", payload)
    assert (off, total) == (0, len(events)) and payload[8:] == events[:200]
    payload = _ask(app, ln, link.LOG_FETCH, struct.pack("<I", 5))[2]
    assert payload[8:] == events[5:205]
    payload = _ask(app, ln, link.LOG_FETCH, struct.pack("<I", 0xFFFFFFFF))[2]
    assert struct.unpack_from("<II", payload) == (0xFFFFFFFF, len(events))
    assert payload[8:] == b""  # past the end: an empty chunk
    app.seclog.event("W", "TEST", "security line")
    app.seclog.flush()
    payload = _ask(app, ln, link.LOG_FETCH, struct.pack("<IB", 0, 1))[2]
    assert b"security line" in payload[8:]
    payload = _ask(app, ln, link.LOG_FETCH, struct.pack("<IB", 0, 2))[2]
    assert payload[8:] == events[:200]  # 2 is not the security log
    try:
        _ask(app, ln, link.LOG_FETCH, b"\x00\x00\x00")
        raise AssertionError("a short fetch was taken")
    except ValueError:
        pass
    b3, app3, ln3 = _app("svcnolog")
    import os

    for name in ("events.log", "security.log"):
        try:
            os.remove(b3.ROOT + "/" + name)
        except OSError:
            pass
    app3.log.flush = lambda *a: None
    payload = _ask(app3, ln3, link.LOG_FETCH, struct.pack("<IB", 0, 1))[2]
    assert payload == struct.pack("<II", 0, 0)


def test_provision_needs_presence_first_and_an_unknown_type_is_unknown():
    b, app, ln = _app("svcprov")
    key = bytes(range(32))
    assert _ask(app, ln, link.PROVISION, key) == ("nak", link.PROVISION, link.R_DENIED)
    app.mode = MODE_MAINTENANCE
    assert _ask(app, ln, link.PROVISION, key) == ("ack", link.PROVISION)
    assert app.auth.hmac is not None
    app.mode = MODE_BUTTON  # with a key, a new one came signed (the link checked it)
    assert _ask(app, ln, link.PROVISION, bytes(32)) == ("ack", link.PROVISION)
    assert _ask(app, ln, 0x7F) == ("nak", 0x7F, link.R_UNKNOWN)
