"""A GATT server's attribute table, laid out as BLE stacks lay it out, and the client
procedures that read it: one model for the emulated armband (hil/myo.py) and for the
emulated radio between MicroPython instances (hil/radio.py), so the handles the device
sees and the discovery results it gets come from one place, held to MicroPython's own
Bluetooth tests.

Layout (NimBLE's, and the Nordic SoftDevice's in the Myo): each service is a declaration
(0x2800) followed by its characteristics; each characteristic a declaration (0x2803),
its value, a client characteristic configuration descriptor (CCCD, 0x2902) when it
notifies or indicates, then its other descriptors.

Discovery, as MicroPython on NimBLE reports it:
- services: every primary service, or those with one UUID, with start and end handles;
- characteristics in [start, end]: (end, value, properties, uuid), where a
  characteristic's end is one before the next characteristic's declaration, or the end
  of the query range for the last one (modbluetooth_nimble.c, ble_gattc_characteristic_cb);
- descriptors in [start, end]: every attribute after `start` up to `end`, declarations
  and values included (ATT Find Information, which NimBLE starts at start + 1: callers
  pass a characteristic's value handle as start).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

PRIMARY_SERVICE = 0x2800
CHARACTERISTIC = 0x2803
CCCD = 0x2902
READ, WRITE_NO_RESPONSE, WRITE, NOTIFY, INDICATE = 0x02, 0x04, 0x08, 0x10, 0x20
# MicroPython's access flags beyond the properties byte (bluetooth.FLAG_*_ENCRYPTED ...)
READ_ENCRYPTED, WRITE_ENCRYPTED = 0x0200, 0x1000


def uuid16(short: int) -> bytes:
    """On-air (little-endian) bytes of a 16-bit UUID."""
    return struct.pack("<H", short)


def uuid_text(le: bytes) -> str:
    """The 128-bit text form (bleak's, CoreBluetooth's) of on-air UUID bytes."""
    b = bytes(le[::-1])
    if len(b) == 2:
        b = b"\x00\x00" + b + bytes.fromhex("00001000800000805f9b34fb")
    h = b.hex()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


@dataclass
class Descriptor:
    uuid: bytes
    flags: int = READ | WRITE


@dataclass
class CharDef:
    uuid: bytes
    flags: int  # properties byte plus MicroPython's encryption flags
    value: bytes = b""
    descriptors: list[Descriptor] = field(default_factory=list)


@dataclass
class ServiceDef:
    uuid: bytes
    chars: list[CharDef] = field(default_factory=list)


@dataclass
class Attribute:
    handle: int
    type: bytes  # the attribute type's UUID (0x2800, 0x2803, 0x2902 or the value's own)
    flags: int = 0  # what a client may do to it (values and descriptors)
    value: bytes = b""


@dataclass
class Characteristic:
    decl: int
    value: int
    flags: int
    uuid: bytes
    cccd: int | None
    descriptors: list[int]

    @property
    def props(self) -> int:
        return self.flags & 0xFF


@dataclass
class Service:
    start: int
    end: int
    uuid: bytes
    chars: list[Characteristic]


class Database:
    """The attribute table of `services`, numbered from `first`."""

    def __init__(self, services: list[ServiceDef], first: int = 1) -> None:
        self.attrs: dict[int, Attribute] = {}
        self.services: list[Service] = []
        h = first
        for sd in services:
            start = h
            self._add(h, uuid16(PRIMARY_SERVICE), READ, sd.uuid)
            h += 1
            chars = []
            for cd in sd.chars:
                decl = h
                value = h + 1
                self._add(decl, uuid16(CHARACTERISTIC), READ,
                          struct.pack("<BH", cd.flags & 0xFF, value) + cd.uuid)
                self._add(value, cd.uuid, cd.flags, cd.value)
                h += 2
                cccd = None
                if cd.flags & (NOTIFY | INDICATE):
                    cccd = h
                    self._add(h, uuid16(CCCD), READ | WRITE, b"\x00\x00")
                    h += 1
                dscs = []
                for d in cd.descriptors:
                    self._add(h, d.uuid, d.flags)
                    dscs.append(h)
                    h += 1
                chars.append(Characteristic(decl, value, cd.flags, cd.uuid, cccd, dscs))
            self.services.append(Service(start, h - 1, sd.uuid, chars))
        self.end = h - 1
        self.chars = {c.value: c for s in self.services for c in s.chars}
        self.cccds = {c.cccd: c for c in self.chars.values() if c.cccd is not None}

    def _add(self, handle: int, type_: bytes, flags: int, value: bytes = b"") -> None:
        self.attrs[handle] = Attribute(handle, bytes(type_), flags, bytes(value))

    def handles(self) -> tuple[tuple[int, ...], ...]:
        """What MicroPython's gatts_register_services returns: per service, each
        characteristic's value handle followed by its own descriptors' (CCCDs excluded)."""
        out = []
        for s in self.services:
            hs: list[int] = []
            for c in s.chars:
                hs.append(c.value)
                hs.extend(c.descriptors)
            out.append(tuple(hs))
        return tuple(out)

    def find(self, uuid: bytes) -> Characteristic:
        for c in self.chars.values():
            if c.uuid == uuid:
                return c
        raise KeyError(uuid_text(uuid))

    # client procedures ----------------------------------------------------------------

    def discover_services(self, uuid: bytes | None = None) -> list[tuple[int, int, bytes]]:
        return [(s.start, s.end, s.uuid) for s in self.services
                if uuid is None or s.uuid == uuid]

    def discover_characteristics(self, start: int, end: int, uuid: bytes | None = None
                                 ) -> list[tuple[int, int, int, bytes]]:
        found = sorted((c for c in self.chars.values() if start <= c.decl <= end),
                       key=lambda c: c.decl)
        out = []
        for i, c in enumerate(found):
            last = found[i + 1].decl - 1 if i + 1 < len(found) else end
            if uuid is None or c.uuid == uuid:
                out.append((last, c.value, c.props, c.uuid))
        return out

    def discover_descriptors(self, start: int, end: int) -> list[tuple[int, bytes]]:
        return [(h, self.attrs[h].type) for h in sorted(self.attrs) if start < h <= end]
