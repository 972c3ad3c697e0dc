"""A bleak backend over the emulated radio, so the host's real `bleak.BleakClient` code
talks to the emulated device (no BlueZ, CoreBluetooth or WinRT stack exists here).

    BleakClient(address, backend=backend_for(rig.host_radio))

BleakClient's front end (characteristic lookup, notify wrapping, pairing flags) runs as
is; only the OS radio layer underneath is the emulator's.
"""

from __future__ import annotations

import asyncio
import time
import uuid as uuidlib
from typing import Any

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakError

from hil.ble_host import EmulatedHostAdapter
from host.firmware import use_firmware

use_firmware()
from drivers import ble_link  # noqa: E402  (the service's UUIDs, as the device declares them)

_PROPS = {0x0002: "read", 0x0004: "write-without-response", 0x0008: "write", 0x0010: "notify"}


def _uuid_str(le: bytes) -> str:
    return str(uuidlib.UUID(bytes=bytes(le[::-1])))


def backend_for(adapter: EmulatedHostAdapter) -> type[BaseBleakClient]:
    class EmulatedBleakBackend(BaseBleakClient):
        def __init__(self, address_or_ble_device: Any, **kwargs: Any) -> None:
            super().__init__(address_or_ble_device,
                             disconnected_callback=kwargs.get("disconnected_callback"),
                             timeout=kwargs.get("timeout", 10.0))

        @property
        def mtu_size(self) -> int:
            return 23

        @property
        def is_connected(self) -> bool:
            return adapter.conn is not None

        async def connect(self, pair: bool, **kwargs: Any) -> None:
            adapter.connect()
            deadline = time.monotonic() + self._timeout
            while adapter.conn is None:
                if time.monotonic() > deadline:
                    raise BleakError(f"device {self.address} not found (not advertising?)")
                await asyncio.sleep(0.002)
            self.services = self._discover()
            if pair:
                await self.pair()

        def _discover(self) -> BleakGATTServiceCollection:
            coll = BleakGATTServiceCollection()
            svc = BleakGATTService(None, 1, ble_link.SERVICE_UUID)
            coll.add_service(svc)
            for le, (handle, flags) in sorted(adapter.chars.items(), key=lambda c: c[1][0]):
                props = [name for bit, name in _PROPS.items() if flags & bit]
                coll.add_characteristic(BleakGATTCharacteristic(
                    None, handle, _uuid_str(le), props, lambda: 20, svc))  # type: ignore[arg-type]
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

        async def read_gatt_descriptor(self, descriptor: Any, **kwargs: Any) -> bytearray:
            raise BleakError("descriptors are not emulated")

        async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any,
                                  response: bool) -> None:
            le = uuidlib.UUID(characteristic.uuid).bytes[::-1]
            adapter.write(le, bytes(data))

        async def write_gatt_descriptor(self, descriptor: Any, data: Any) -> None:
            raise BleakError("descriptors are not emulated")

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
