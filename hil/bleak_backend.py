"""Bleak backends over the emulated radio, so the host's real `bleak.BleakClient` code
talks to the emulated device or armband (no BlueZ, CoreBluetooth or WinRT stack exists
here).

    BleakClient(address, backend=backend_for(rig.host_radio))      # the orthosis
    BleakClient(address, backend=myo_backend_for(EmulatedMyo(...)))  # a Myo, directly

BleakClient's front end (characteristic lookup, notify wrapping, pairing flags) runs as
is; only the OS radio layer underneath is the emulator's.
"""

from __future__ import annotations

import asyncio
import struct
import threading
import time
import uuid as uuidlib
from typing import Any

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakError, BleakGATTProtocolError

from hil import gatt
from hil import myo as emu
from hil.ble_host import EmulatedHostAdapter
from hil.myo import EmulatedMyo
from host.firmware import use_firmware

use_firmware()
from drivers import ble_link  # noqa: E402  (the service's UUIDs, as the device declares them)

_PROPS = {0x0002: "read", 0x0004: "write-without-response", 0x0008: "write", 0x0010: "notify",
          0x0020: "indicate"}
_CCCD = "00002902-0000-1000-8000-00805f9b34fb"
# what a descriptor discovery also reports that BlueZ does not call a descriptor
_DECLARATIONS = (gatt.uuid16(gatt.PRIMARY_SERVICE), gatt.uuid16(gatt.CHARACTERISTIC))


class _EmulatedBackend(BaseBleakClient):
    """What both emulated backends share: construction, MTU, no descriptors, waiting for
    the radio, and building bleak's service collection."""

    def __init__(self, address_or_ble_device: Any, **kwargs: Any) -> None:
        super().__init__(address_or_ble_device,
                         disconnected_callback=kwargs.get("disconnected_callback"),
                         timeout=kwargs.get("timeout", 10.0))

    @property
    def mtu_size(self) -> int:
        return 23

    async def read_gatt_descriptor(self, descriptor: Any, **kwargs: Any) -> bytearray:
        raise BleakError("descriptors are not emulated")

    async def write_gatt_descriptor(self, descriptor: Any, data: Any) -> None:
        raise BleakError("descriptors are not emulated")

    async def _until(self, done, failure: str) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + self._timeout
        while not done():
            if time.monotonic() > deadline:
                raise BleakError(failure)
            await asyncio.sleep(0.002)

    @staticmethod
    def _add_char(coll: BleakGATTServiceCollection, svc: BleakGATTService, handle: int,
                  uuid_le: bytes, flags: int) -> None:
        props = [name for bit, name in _PROPS.items() if flags & bit]
        coll.add_characteristic(BleakGATTCharacteristic(
            None, handle, gatt.uuid_text(uuid_le), props, lambda: 20, svc))  # type: ignore[arg-type]


def backend_for(adapter: EmulatedHostAdapter) -> type[BaseBleakClient]:
    class EmulatedBleakBackend(_EmulatedBackend):
        @property
        def is_connected(self) -> bool:
            return adapter.conn is not None

        async def connect(self, pair: bool, **kwargs: Any) -> None:
            adapter.connect()
            await self._until(lambda: adapter.conn is not None,
                              f"device {self.address} not found (not advertising?)")
            self.services = self._discover()
            if pair:
                await self.pair()

        def _discover(self) -> BleakGATTServiceCollection:
            coll = BleakGATTServiceCollection()
            svc = BleakGATTService(None, 1, ble_link.SERVICE_UUID)
            coll.add_service(svc)
            for le, (handle, flags) in sorted(adapter.chars.items(), key=lambda c: c[1][0]):
                self._add_char(coll, svc, handle, le, flags)
            return coll

        async def disconnect(self) -> None:
            adapter.disconnect()

        async def pair(self, *args: Any, **kwargs: Any) -> None:
            adapter.pair(bond=True)
            await asyncio.sleep(0.05)

        async def unpair(self) -> None:
            raise BleakError("unpair is not emulated")

        async def read_gatt_char(self, characteristic: BleakGATTCharacteristic,
                                 **kwargs: Any) -> bytearray:
            raise BleakError("the link characteristics are not readable")

        async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any,
                                  response: bool) -> None:
            le = uuidlib.UUID(characteristic.uuid).bytes[::-1]
            adapter.write(le, bytes(data))

        async def start_notify(self, characteristic: BleakGATTCharacteristic,
                               callback: NotifyCallback, **kwargs: Any) -> None:
            loop = asyncio.get_running_loop()
            handle = characteristic.handle

            def on_notify(h: int, data: bytes) -> None:
                if h == handle:
                    loop.call_soon_threadsafe(callback, bytearray(data))

            adapter.on_notify = on_notify

        async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
            adapter.on_notify = None

    return EmulatedBleakBackend


def myo_backend_for(myo: EmulatedMyo, speed: float = 1.0) -> type[BaseBleakClient]:
    """A bleak backend whose radio reaches an emulated Myo directly (the paper's setup
    without the orthosis: a PC and an armband), as BlueZ presents it: on connect the MTU
    exchange and a full discovery over the radio (services, then each service's
    characteristics, then each characteristic's descriptors); a characteristic's handle
    is its declaration handle, one below its value (BlueZ names its D-Bus objects after
    the declaration: char0018 for the command value 0x19), a descriptor's its own; the
    GAP and GATT services are bluetoothd's and never exported. Reads and writes with
    response wait for the armband's answer and raise its ATT error; notifications and
    indications (confirmed by the stack, as BlueZ does) reach start_notify's callback.
    The armband's clock runs at `speed` times wall time in a pump thread."""

    class EmulatedMyoBackend(_EmulatedBackend):
        def __init__(self, address_or_ble_device: Any, **kwargs: Any) -> None:
            super().__init__(address_or_ble_device, **kwargs)
            self._conn: int | None = None
            self._mtu = 23
            self._callbacks: dict[int, NotifyCallback] = {}  # value handle -> callback
            self._inbox: list[tuple[int, bytes]] = []  # answers to the pending procedure
            self._lock = myo.lock
            self._att = asyncio.Lock()  # one ATT request at a time, as on any bearer
            self._t0 = time.monotonic()
            self._stop = threading.Event()
            self._loop: asyncio.AbstractEventLoop | None = None
            self._pump = threading.Thread(target=self._run, daemon=True)
            self._closing = False

        def _now(self) -> int:
            return round((time.monotonic() - self._t0) * speed * 1e6)

        def _run(self) -> None:
            while not self._stop.is_set():
                with self._lock:
                    events = myo.events_until(self._now())
                for _t, code, payload in events:
                    self._event(code, payload)
                time.sleep(0.002)

        def _event(self, code: int, payload: bytes) -> None:
            if code == emu.PERIPHERAL_CONNECT:
                self._conn = int.from_bytes(payload[:2], "little")
            elif code == emu.PERIPHERAL_DISCONNECT:
                was, self._conn = self._conn, None
                cb = self._disconnected_callback
                if was is not None and not self._closing and cb is not None \
                        and self._loop is not None:
                    self._loop.call_soon_threadsafe(cb)
            elif code in (emu.NOTIFY_EV, emu.INDICATE_EV):
                handle = int.from_bytes(payload[2:4], "little")
                cb = self._callbacks.get(handle)
                if cb is not None and self._loop is not None:
                    self._loop.call_soon_threadsafe(cb, bytearray(payload[4:]))
            else:
                with self._lock:
                    self._inbox.append((code, bytes(payload)))

        def _request(self, op: int, payload: bytes) -> None:
            with self._lock:
                myo.request(self._now(), op, payload)

        async def _procedure(self, op: int, payload: bytes, done: int) -> list[tuple[int, bytes]]:
            """One GATT procedure: the request, then every answer up to its `done` event."""
            async with self._att:
                with self._lock:
                    self._inbox.clear()
                self._request(op, self._conn_bytes() + payload)
                deadline = time.monotonic() + self._timeout
                while True:
                    with self._lock:
                        got = list(self._inbox)
                    if any(code == done for code, _ in got):
                        return got
                    if self._conn is None:
                        raise BleakError("Not connected")
                    if time.monotonic() > deadline:
                        raise BleakError(f"no answer to GATT request {op}")
                    await asyncio.sleep(0.002)

        @staticmethod
        def _status(events: list[tuple[int, bytes]], done: int) -> None:
            for code, p in events:
                if code == done:
                    status = int.from_bytes(p[4:6], "little")
                    if status:
                        raise BleakGATTProtocolError(status)

        @property
        def is_connected(self) -> bool:
            return self._conn is not None

        @property
        def mtu_size(self) -> int:
            return self._mtu

        async def connect(self, pair: bool, **kwargs: Any) -> None:
            self._loop = asyncio.get_running_loop()
            self._pump.start()
            # BlueZ asks for no connection interval: the armband's default applies
            self._request(emu.OP_CONNECT, struct.pack("<BIII", 0, 2000, 0, 0) + emu.ADDRESS)
            await self._until(lambda: self._conn is not None,
                              f"Myo {self.address} did not answer")
            got = await self._procedure(emu.OP_MTU, struct.pack("<H", 517), emu.MTU_EXCHANGED)
            self._mtu = int.from_bytes(got[-1][1][2:4], "little")
            self.services = await self._discover()

        async def _discover(self) -> BleakGATTServiceCollection:
            coll = BleakGATTServiceCollection()
            got = await self._procedure(emu.OP_DISC_SVC, b"", emu.SERVICE_DONE)
            services = [struct.unpack_from("<HHH", p) + (p[6:],) for code, p in got
                        if code == emu.SERVICE_RESULT]
            for _, start, end, suuid in services:
                if suuid in (gatt.uuid16(0x1800), gatt.uuid16(0x1801)):
                    continue  # bluetoothd's own: not exported
                svc = BleakGATTService(None, start, gatt.uuid_text(suuid))
                coll.add_service(svc)
                got = await self._procedure(emu.OP_DISC_CHR, struct.pack("<HH", start, end),
                                            emu.CHAR_DONE)
                chars = [struct.unpack_from("<HHHB", p) + (p[7:],) for code, p in got
                         if code == emu.CHAR_RESULT]
                for _, last, value, props, cuuid in chars:
                    char = BleakGATTCharacteristic(
                        None, value - 1, gatt.uuid_text(cuuid),
                        [name for bit, name in _PROPS.items() if props & bit],
                        lambda: self._mtu - 3, svc)  # type: ignore[arg-type]
                    coll.add_characteristic(char)
                    got = await self._procedure(emu.OP_DISC_DSC,
                                                struct.pack("<HH", value, last), emu.DSC_DONE)
                    for code, p in got:
                        if code == emu.DSC_RESULT:
                            h = int.from_bytes(p[2:4], "little")
                            if p[4:] not in _DECLARATIONS:
                                coll.add_descriptor(BleakGATTDescriptor(
                                    None, h, gatt.uuid_text(p[4:]), char))
            return coll

        async def disconnect(self) -> None:
            self._closing = True
            if self._conn is not None:
                self._request(emu.OP_DISCONNECT, self._conn.to_bytes(2, "little"))
                await self._until(lambda: self._conn is None, "the Myo did not let go")
            self._stop.set()

        async def pair(self, *args: Any, **kwargs: Any) -> None:
            raise BleakError("the Myo does not pair")

        async def unpair(self) -> None:
            raise BleakError("the Myo does not pair")

        def _conn_bytes(self) -> bytes:
            if self._conn is None:
                raise BleakError("Not connected")
            return self._conn.to_bytes(2, "little")

        async def _read(self, handle: int) -> bytearray:
            got = await self._procedure(emu.OP_READ, handle.to_bytes(2, "little"),
                                        emu.READ_DONE)
            self._status(got, emu.READ_DONE)
            return bytearray(next(p[4:] for code, p in got if code == emu.READ_RESULT))

        async def _write(self, handle: int, data: bytes, response: bool) -> None:
            head = handle.to_bytes(2, "little") + bytes((1 if response else 0,))
            if response:
                got = await self._procedure(emu.OP_WRITE, head + data, emu.WRITE_DONE)
                self._status(got, emu.WRITE_DONE)
            else:
                self._request(emu.OP_WRITE, self._conn_bytes() + head + data)

        async def read_gatt_char(self, characteristic: BleakGATTCharacteristic,
                                 **kwargs: Any) -> bytearray:
            return await self._read(characteristic.handle + 1)

        async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any,
                                  response: bool) -> None:
            await self._write(characteristic.handle + 1, bytes(data), response)

        async def read_gatt_descriptor(self, descriptor: Any, **kwargs: Any) -> bytearray:
            return await self._read(descriptor.handle)

        async def write_gatt_descriptor(self, descriptor: Any, data: Any) -> None:
            await self._write(descriptor.handle, bytes(data), True)

        async def start_notify(self, characteristic: BleakGATTCharacteristic,
                               callback: NotifyCallback, **kwargs: Any) -> None:
            # BlueZ's StartNotify: notifications where the characteristic has them,
            # else indications, through its CCCD
            cccd = characteristic.get_descriptor(_CCCD)
            if cccd is None:
                raise BleakError(f"{characteristic.uuid} has no CCCD")
            self._callbacks[characteristic.handle + 1] = callback
            bits = 1 if "notify" in characteristic.properties else 2
            await self._write(cccd.handle, bits.to_bytes(2, "little"), True)

        async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
            cccd = characteristic.get_descriptor(_CCCD)
            if cccd is not None:
                await self._write(cccd.handle, b"\x00\x00", True)
            self._callbacks.pop(characteristic.handle + 1, None)

    return EmulatedMyoBackend
