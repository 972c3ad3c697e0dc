"""Host side of the device link: the same frames and MACs as the firmware (core.frames,
core.link, core.auth, imported), over USB serial with pyserial or over BLE with bleak.

    with DeviceLink(SerialTransport("/dev/ttyACM0"), key=secret) as dev:
        dev.hello()
        dev.set_mode("host")
        dev.tendon(0.5)
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from host.firmware import use_firmware

use_firmware()
from core import auth, config, faults, frames, link, telemetry  # noqa: E402

MODES = {"emg": 0, "button": 1, "host": 2, "monitor": 3}
MODE_NAMES = {v: k for k, v in MODES.items()} | {4: "maintenance",
                                                  link.MODE_WITHHELD: "not told (key not proved)"}
REASONS = {link.R_VERSION: "protocol version", link.R_MALFORMED: "malformed",
           link.R_UNAUTH: "not authenticated", link.R_REPLAY: "replayed",
           link.R_UNKNOWN: "unknown message", link.R_DENIED: "refused in this state",
           link.R_NOKEY: "device not provisioned",
           link.R_RANGE: "a value outside the configuration schema"}


class LinkError(RuntimeError):
    pass


class Unreachable(LinkError):
    """No device answers: no such port, the port went away (unplugged, powered off), no
    BLE adapter or no such device in range, or no reply in time."""


class Refused(LinkError):
    def __init__(self, typ: int, reason: int):
        self.typ = typ
        self.reason = reason
        super().__init__(f"device refused message {typ:#04x}: {REASONS.get(reason, reason)}")


class Transport(Protocol):
    def write(self, data: bytes) -> None: ...
    def read(self) -> bytes: ...  # whatever arrived, b"" after a short wait
    def close(self) -> None: ...


class SerialTransport:
    """USB CDC (or the emulator's pty) through pyserial."""

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 0.02):
        import serial  # pyserial

        try:
            self._s = serial.Serial(port, baudrate=baudrate, timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            why = getattr(e, "strerror", None) or str(e).split(":")[-1].strip() or str(e)
            raise Unreachable(f"cannot open {port}: {why} (is the orthosis plugged in and "
                              "switched on? check the --port name)") from None

    def write(self, data: bytes) -> None:
        self._s.write(data)

    def read(self) -> bytes:
        n = self._s.in_waiting
        return self._s.read(n if n else 1)

    def close(self) -> None:
        self._s.close()


class BleTransport:
    """The device's BLE host-link service through bleak: connect, pair (the device
    listens only to bonded, encrypted links), subscribe to TX, write RX."""

    CHUNK = 20  # ATT payload at the default MTU

    def __init__(self, address: str, backend: type | None = None, timeout: float = 10.0):
        import asyncio

        from bleak import BleakClient

        from drivers import ble_link

        self._rx_uuid, self._tx_uuid = ble_link.RX_UUID, ble_link.TX_UUID
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self._inbox: queue.Queue[bytes] = queue.Queue()
        try:
            self._client = BleakClient(address, timeout=timeout, pair=True, backend=backend)
            self._run(self._client.connect())
            self._run(self._client.start_notify(self._tx_uuid, self._on_notify))
        except Exception as e:  # bleak: no adapter (BlueZ), not found, pairing refused
            self._loop.call_soon_threadsafe(self._loop.stop)
            raise Unreachable(f"cannot connect to {address} over BLE: "
                              f"{str(e).strip() or type(e).__name__} (is Bluetooth on, the "
                              "orthosis switched on, in range and bonded?)") from None

    def _run(self, coro):  # type: ignore[no-untyped-def]
        import asyncio

        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout=30)

    def _on_notify(self, _char: object, data: bytearray) -> None:
        self._inbox.put(bytes(data))

    def write(self, data: bytes) -> None:
        for i in range(0, len(data), self.CHUNK):
            self._run(self._client.write_gatt_char(self._rx_uuid, data[i:i + self.CHUNK],
                                                   response=False))

    def read(self) -> bytes:
        try:
            return self._inbox.get(timeout=0.02)
        except queue.Empty:
            return b""

    def close(self) -> None:
        try:
            self._run(self._client.disconnect())
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=2)


@dataclass(frozen=True)
class Info:
    version: int
    device_id: bytes
    nonce: bytes
    provisioned: bool
    mode: int
    faults: int
    last_counter: int
    model: str


def parse_info(payload: bytes) -> Info:
    fmt = "<B8s8sBBHI"
    head = struct.calcsize(fmt)
    if len(payload) < head:
        raise LinkError(f"INFO too short ({len(payload)} bytes)")
    v, dev, nonce, prov, mode, faults, last = struct.unpack_from(fmt, payload)
    return Info(v, dev, nonce, bool(prov), mode, faults, last, payload[head:].decode())


POLL_FRESH_S = 0.2  # the reader polls every ~20 ms (a transport read's wait)


class DeviceLink:
    def __init__(self, transport: Transport, key: bytes | None = None, timeout: float = 3.0):
        self.transport = transport
        self.timeout = timeout
        self._hmac = auth.Hmac(key) if key is not None else None
        self._proved = False
        self.info: Info | None = None
        self.counter = 0
        self.telemetry: list[tuple] = []
        self.logs: list[str] = []
        self.on_telemetry: Callable[[tuple], None] | None = None
        self.on_raw: Callable[[int, bytes], None] | None = None  # (device ticks, payload)
        self.error: Exception | None = None
        # set while the device must stream (a recording, a check: telemetry at 50 Hz):
        # this long without one frame, it is lost, whatever the transport says (a board
        # that hangs and resets keeps its USB port open, so no read ever fails)
        self.silence_s: float | None = None
        self.heard = time.monotonic()  # the last frame from the device
        self._polled = self.heard  # the reader's last look at the transport
        self._replies: queue.Queue[tuple[int, bytes]] = queue.Queue()
        self._decoder = frames.Decoder()
        self._wire = bytearray(frames.MAX_WIRE + 1)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        self._lock = threading.RLock()  # one request at a time, counters sent in order

    def __enter__(self) -> DeviceLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=2)
        self.transport.close()

    # receiving ---------------------------------------------------------------------------

    def _read_loop(self) -> None:
        d = self._decoder
        while not self._stop.is_set():
            try:
                data = self.transport.read()
            except Exception as e:  # port gone (device unplugged, emulator stopped)
                self.error = e
                return
            self._polled = time.monotonic()
            for b in data:
                n = d.feed(b)
                if n >= 2:
                    self.heard = time.monotonic()
                    self._dispatch(d.body[1], bytes(d.body[2:n]))

    def _dispatch(self, typ: int, payload: bytes) -> None:
        if typ == link.TELEMETRY:
            rec = telemetry.unpack(payload)
            self.telemetry.append(rec)
            if self.on_telemetry is not None:
                self.on_telemetry(rec)
        elif typ == link.LOG_LINE:
            self.logs.append(payload.decode(errors="replace"))
        elif typ == link.RAW_EMG:
            if self.on_raw is not None and len(payload) == 20:
                self.on_raw(struct.unpack_from("<I", payload)[0], payload[4:])
        else:
            self._replies.put((typ, payload))

    @property
    def corrupt_frames(self) -> int:
        return self._decoder.bad

    # sending -----------------------------------------------------------------------------

    def send_raw(self, body: bytes) -> None:
        """Frame one message body and write it (tests use this to replay or forge)."""
        w = frames.encode(body, len(body), self._wire)
        self.transport.write(bytes(self._wire[:w]))

    def signed(self, typ: int, inner: bytes = b"") -> bytes:
        """The body of an authenticated message, taking the next counter value."""
        if self._hmac is None or self.info is None:
            raise LinkError("no device secret or no HELLO yet: cannot authenticate")
        self.counter += 1
        return link.body(typ, link.sign(self._hmac, self.info.nonce, typ, self.counter, inner))

    def authed(self, typ: int, inner: bytes = b"",
               expect: tuple[int, ...] = (link.ACK,)) -> tuple[int, bytes]:
        """Sign and send under one lock: two threads (a lease beside a protocol) cannot
        send their counters out of order, which the device would refuse as replays."""
        with self._lock:
            got = self.request(self.signed(typ, inner), expect)
            self._proved = True  # the device took a MAC under our key on this link
            return got

    def request(self, body: bytes, expect: tuple[int, ...]) -> tuple[int, bytes]:
        typ = body[1]
        with self._lock:
            while not self._replies.empty():
                self._replies.get_nowait()
            self.check_alive()
            try:
                self.send_raw(body)
            except OSError as e:
                self.error = e
                self.check_alive()
            deadline = time.monotonic() + self.timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise Unreachable(f"the device did not answer in {self.timeout:g} s (is "
                                      "it switched on? check the cable or the radio)")
                try:  # short waits: a port that goes away is noticed at once
                    rtyp, payload = self._replies.get(timeout=min(left, 0.1))
                except queue.Empty:
                    self.check_alive()
                    continue
                if rtyp == link.NAK and payload[:1] == bytes((typ,)):
                    raise Refused(typ, payload[1])
                if rtyp in expect and (rtyp != link.ACK or payload[:1] == bytes((typ,))):
                    return rtyp, payload

    def check_alive(self) -> None:
        """Raise Unreachable if the device is gone: the port failed, a request went
        unanswered, or it has sent nothing for silence_s (when set)."""
        now = time.monotonic()
        quiet = now - self.heard
        # silent only as the reader saw it: after this process was not scheduled for a
        # while, what the device sent meanwhile is still unread, not missing
        looked = now - self._polled < POLL_FRESH_S
        if self.error is None and self.silence_s is not None and quiet > self.silence_s \
                and looked:
            self.error = Unreachable(f"the device sent nothing for {quiet:.1f} s (hung, "
                                     "reset or off): check it and the cable, then connect "
                                     "again")
        if isinstance(self.error, Unreachable):  # already says what happened
            raise Unreachable(str(self.error))
        if self.error is not None:
            raise Unreachable(f"the device went away ({self.error}): check the cable or "
                              "the power, then connect again")

    # the device's operations -------------------------------------------------------------------

    def hello(self, prove: bool = True) -> Info:
        """INFO. Over BLE the device tells a host that has not proved its key only who it
        is (no mode, faults or model): with a key (and `prove`), this proves it (AUTH) and
        asks again."""
        _, payload = self.request(link.body(link.HELLO), (link.INFO,))
        self.info = parse_info(payload)
        self.counter = max(self.counter, self.info.last_counter)
        if prove and self.info.mode == link.MODE_WITHHELD and self._hmac is not None \
                and self.info.provisioned and not self._proved:
            self.authed(link.AUTH)
            return self.hello()
        return self.info

    def provision(self, key: bytes) -> None:
        """Set the device secret (first time: USB only; later: authenticated by the old)."""
        if self.info is None:
            self.hello()
        assert self.info is not None
        body = (self.signed(link.PROVISION, key) if self.info.provisioned and self._hmac
                else link.body(link.PROVISION, key))
        self.request(body, (link.ACK,))
        self._hmac = auth.Hmac(key)
        self.hello()

    def wait_ready(self, timeout: float = 10.0) -> Info:
        """HELLO until the device reports no safety fault (booted, load cell tared)."""
        deadline = time.monotonic() + timeout
        while True:
            info = self.hello()
            if not info.faults & faults.SAFE_MASK or time.monotonic() > deadline:
                return info
            time.sleep(0.05)

    def set_mode(self, mode: str) -> None:
        self.authed(link.MODE, bytes((MODES[mode],)))

    def mode(self) -> str:
        return MODE_NAMES.get(self.hello().mode, "?")

    def tendon(self, fraction: float, at_tick: int | None = None) -> None:
        """Tendon target as a share of the stroke (host mode), now or at a device tick."""
        permille = round(min(max(fraction, 0.0), 1.0) * 1000)
        inner = struct.pack("<H", permille)
        if at_tick is not None:
            inner += struct.pack("<I", at_tick & 0x3FFFFFFF)
        self.authed(link.TENDON, inner)

    def keepalive(self) -> None:
        """Renew the lease on a host-commanded target (the device drops it after
        host_lease_ms without an authenticated message)."""
        self.authed(link.KEEPALIVE)

    @contextmanager
    def lease(self, every_s: float = 0.5) -> Iterator[None]:
        """Hold the host-commanded target while inside: KEEPALIVE every every_s from a
        thread of its own. If the host dies, so does the lease, and the device lets go."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(every_s):
                try:
                    self.keepalive()
                except Exception as e:  # refused, or the port is gone: the lease lapses
                    self.error = e
                    return

        worker = threading.Thread(target=beat, daemon=True)
        worker.start()
        try:
            yield
        finally:
            stop.set()
            worker.join(timeout=every_s + self.timeout)

    def config_get(self, key: str) -> object:
        import json

        _, payload = self.request(link.body(link.CONFIG_GET, key.encode()), (link.CONFIG,))
        return json.loads(payload)[key]

    def config_set(self, **changes: object) -> None:
        """Checked against the device's own schema first: a bad value is a ValueError
        naming the key, and nothing is sent."""
        import json

        err = config.merge(dict(config.DEFAULTS), changes)
        if err:
            raise ValueError(f"config: {err}")
        self.authed(link.CONFIG_SET, json.dumps(changes).encode())

    def model_info(self) -> dict:
        import json

        _, payload = self.request(link.body(link.MODEL_INFO), (link.MODEL,))
        return json.loads(payload)

    def fetch_log(self, security: bool = False) -> str:
        """The device's event log, or with `security` its security log."""
        out = bytearray()
        while True:
            which = b"\x01" if security else b""
            _, payload = self.request(link.body(link.LOG_FETCH, struct.pack("<I", len(out))
                                                + which), (link.LOG_CHUNK,))
            _offset, total = struct.unpack_from("<II", payload)
            out.extend(payload[8:])
            if len(payload) == 8 or len(out) >= total:
                return out.decode(errors="replace")


def load_key(path: Path) -> bytes:
    key = path.read_bytes()
    if len(key) != auth.KEY_LEN:
        raise LinkError(f"{path}: a device secret is {auth.KEY_LEN} bytes, found {len(key)}")
    return key
