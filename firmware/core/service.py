"""Answers host-link messages (core.link): information, configuration, host-commanded
tendon, mode, model package info, event log. Authentication already happened in the
link; this module only sees messages that passed it."""
import json
import struct

from core import config, link
from core.app import MODE_EMG, MODE_HOST, MODE_MAINTENANCE, MODE_MONITOR
from core.log import LOG_FILE, SECURITY_FILE


def handle(app, ln, typ, body, start, end):
    payload = memoryview(body)[start:end]
    if typ == link.HELLO:
        a = ln.auth
        if ln.authed:
            mode, flags, model = app.mode, app.safety.active | app.info, app.model or ""
        else:  # a BLE host that has not proved the key learns what it needs to prove it
            # (device id, nonce, provisioned, the replay counter to sign above) and nothing
            # of the wearer: no model id, mode (MODE_WITHHELD) or faults (REVIEW11 R11-6)
            mode, flags, model = link.MODE_WITHHELD, 0, ""
        info = struct.pack("<B8s8sBBHI", link.VERSION, app.board.DEVICE_ID, a.hello(),
                           1 if a.hmac is not None else 0, mode, flags, a.last)
        ln.send(link.INFO, info + model.encode())
    elif typ == link.CONFIG_GET:
        key = bytes(payload).decode()
        if key not in app.cfg:
            ln.nak(typ, link.R_MALFORMED)
            return
        ln.send(link.CONFIG, json.dumps({key: app.cfg[key]}).encode())
    elif typ == link.CONFIG_SET:
        changes = json.loads(bytes(payload).decode())
        if not isinstance(changes, dict):
            raise ValueError("config changes must be an object")
        trial = dict(app.cfg)
        err = config.merge(trial, changes)
        if err:  # refused whole, with the reason in the log (which the host sees)
            app.log.event("W", "CONFIG", "refused over %s: %s" % (ln.name, err))
            ln.nak(typ, link.R_RANGE)
            return
        config.save(app.board.ROOT, changes)  # atomic; raises (-> NAK) and changes nothing
        app.cfg.update(trial)
        if app.intent is not None:
            app.intent.thresholds.l_open = app.cfg["l_open"]
            app.intent.thresholds.l_close = app.cfg["l_close"]
        later = [k for k in changes if k not in ("l_open", "l_close", "stream_raw")]
        app.log.event("I", "CONFIG", "set %s over %s%s" % (
            ",".join(changes), ln.name,
            "; %s at the next boot" % ",".join(later) if later else ""))
        ln.ack(typ)
    elif typ == link.MODE:
        want = payload[0] if len(payload) == 1 else 255
        if want > MODE_MONITOR or (want == MODE_EMG and app.intent is None) \
                or app.mode == MODE_MAINTENANCE:  # maintenance ends with a restart only
            ln.nak(typ, link.R_DENIED)
            return
        app.set_mode(want)
        app.renew_lease()
        ln.ack(typ)
    elif typ == link.KEEPALIVE:
        app.renew_lease()
        ln.ack(typ)
    elif typ == link.AUTH:  # the link checked the MAC: this host knows the key
        ln.ack(typ)
    elif typ == link.REPL:  # flashing: only with the device in maintenance, over USB, and
        # (core.link) signed with the key once the device has one
        if app.mode != MODE_MAINTENANCE or not ln.usb:
            ln.nak(typ, link.R_DENIED)
            return
        app.seclog.event("W", "MAINTENANCE", "REPL handed to the host over %s" % ln.name)
        ln.ack(typ)
        app.repl_requested = True
    elif typ == link.TENDON:
        # u16 target permille [, u32 device tick to apply it at: a protocol's phases then
        # start on the device's clock, whatever the host's latency]
        if len(payload) not in (2, 6):
            raise ValueError("tendon target is u16 permille [+ u32 tick]")
        if app.mode != MODE_HOST or app.safety.safe():  # a fault holds the tendon released
            ln.nak(typ, link.R_DENIED)
            return
        target = min(struct.unpack_from("<H", payload)[0], 1000)  # permille of the stroke
        if len(payload) == 6:
            app.host_at = struct.unpack_from("<I", payload, 2)[0]
            app.host_next = target
        else:
            app.host_at = None
            app.host_share = target
        app.renew_lease()
        ln.ack(typ)
    elif typ == link.MODEL_INFO:
        summary = app.manifest or dict.fromkeys(link.MODEL_INFO_KEYS)
        ln.send(link.MODEL, json.dumps(summary).encode())
    elif typ == link.LOG_FETCH:
        # u32 offset [, u8 1: the security log instead of the event log]
        if len(payload) < 4:
            raise ValueError("log fetch is u32 offset [+ u8 log]")
        offset = struct.unpack_from("<I", payload)[0]
        name = SECURITY_FILE if len(payload) > 4 and payload[4] == 1 else LOG_FILE
        path = config._join(app.board.ROOT, name)
        try:
            with open(path, "rb") as f:
                total = f.seek(0, 2)
                f.seek(min(offset, total))  # past the end: an empty chunk (no seek > 2**31)
                chunk = f.read(200)
        except OSError:
            total, chunk = 0, b""
        ln.send(link.LOG_CHUNK, struct.pack("<II", offset, total) + chunk)
    elif typ == link.PROVISION:
        # a first secret needs physical presence (maintenance: the button held at
        # power-on); a new one came signed with the current secret (core.link)
        if ln.auth.hmac is None and app.mode != MODE_MAINTENANCE:
            app.seclog.event("W", "PROVISION", "refused over %s: not in maintenance" %
                             ln.name)
            ln.nak(typ, link.R_DENIED)
            return
        ln.auth.provision(bytes(payload))
        app.log.event("I", "PROVISION", "device secret set over %s" % ln.name)
        app.seclog.event("I", "PROVISION", "device secret set over %s" % ln.name)
        ln.ack(typ)
    else:
        ln.nak(typ, link.R_UNKNOWN)
