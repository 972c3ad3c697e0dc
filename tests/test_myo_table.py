"""The emulated armband's attribute table is the Myo's: the handles real clients address
it by (dl-myo's profile, dumped from an armband under BlueZ; myo-raw's CCCD writes; the
table in issue 15), as bleak shows them through the project's backend, and its commands
do what myohw.h says."""

from __future__ import annotations

import asyncio
import struct

from bleak import BleakClient

from hil import gatt
from hil import myo as emu
from hil.bleak_backend import myo_backend_for
from hil.myo import EmulatedMyo

MYO = "d506{:04x}-a904-deb9-4748-2c7f4a124842"
STD = "0000{:04x}-0000-1000-8000-00805f9b34fb"
# dl-myo's myo/profile.py (GATTProfile): handle as bleak under BlueZ reports it
SERVICES = {12: STD.format(0x180A), 15: STD.format(0x180F), 19: MYO.format(0x0001),
            26: MYO.format(0x0002), 33: MYO.format(0x0003), 37: MYO.format(0x0004),
            41: MYO.format(0x0005), 54: MYO.format(0x0006)}
CHARS = {13: (STD.format(0x2A29), ["read"]), 16: (STD.format(0x2A19), ["notify", "read"]),
         20: (MYO.format(0x0101), ["read"]), 22: (MYO.format(0x0201), ["read"]),
         24: (MYO.format(0x0401), ["write"]), 27: (MYO.format(0x0402), ["notify"]),
         30: (MYO.format(0x0502), ["indicate"]), 34: (MYO.format(0x0103), ["indicate"]),
         38: (MYO.format(0x0104), ["notify"]), 42: (MYO.format(0x0105), ["notify"]),
         45: (MYO.format(0x0205), ["notify"]), 48: (MYO.format(0x0305), ["notify"]),
         51: (MYO.format(0x0405), ["notify"]), 55: (MYO.format(0x0602), ["indicate"])}
CCCDS = {16: 18, 27: 29, 30: 32, 34: 36, 38: 40, 42: 44, 45: 47, 48: 50, 51: 53, 55: 57}


def test_bleak_sees_the_armbands_own_table():
    async def dump():
        async with BleakClient("C0:FF:EE:00:00:01",
                               backend=myo_backend_for(EmulatedMyo(None), speed=20.0)) as c:
            return c.services, c.mtu_size

    services, mtu = asyncio.run(dump())
    assert {s.handle: s.uuid for s in services} == SERVICES  # GAP and GATT: bluetoothd's
    chars = {c.handle: (c.uuid, sorted(c.properties)) for c in services.characteristics.values()}
    assert chars == CHARS
    cccds = {c.handle: [d.handle for d in c.descriptors]
             for c in services.characteristics.values() if c.descriptors}
    assert cccds == {ch: [d] for ch, d in CCCDS.items()}
    assert mtu == 23  # the armband's SoftDevice takes no larger ATT MTU


def test_value_handles_are_the_ones_clients_write():
    """myo-raw (BLED112, raw ATT): name 0x03, firmware 0x17, command 0x19, CCCDs 0x1d
    (IMU), 0x24 (classifier), 0x28 (FV), 0x2c.. (EMG); data on 0x1c, 0x23, 0x27."""
    assert (emu.NAME_H, emu.FIRMWARE_H, emu.COMMAND_H) == (0x03, 0x17, 0x19)
    assert (emu.IMU_H, emu.CLASSIFIER_H, emu.FV_H, emu.BATTERY_H) == (0x1C, 0x23, 0x27, 0x11)
    assert emu.EMG_H == (0x2B, 0x2E, 0x31, 0x34)
    db = gatt.Database(emu.table())
    assert [db.chars[h].cccd for h in (0x1C, 0x23, 0x27, *emu.EMG_H)] == \
        [0x1D, 0x24, 0x28, 0x2C, 0x2F, 0x32, 0x35]


def test_discovery_reports_as_micropython_on_nimble_does():
    db = gatt.Database(emu.table())
    # a characteristic ends one before the next declaration; the last at the range's end
    got = db.discover_characteristics(0x13, 0x19)
    assert [(last, value) for last, value, _, _ in got] == [(0x15, 0x15), (0x17, 0x17),
                                                             (0x19, 0x19)]
    # ... across services too: FV's "end" takes in the EMG service's declaration (0x29)
    assert db.discover_characteristics(0x25, 0xFFFF)[0][:2] == (0x29, 0x27)
    # descriptors: every attribute after start, declarations and values too
    found = db.discover_descriptors(0x27, 0x2C)
    assert [h for h, _ in found] == [0x28, 0x29, 0x2A, 0x2B, 0x2C]
    assert found[0][1] == gatt.uuid16(gatt.CCCD)
    assert found[1][1] == gatt.uuid16(gatt.PRIMARY_SERVICE)
    assert [s[:2] for s in db.discover_services(emu.uuid128(0x0005))] == [(0x29, 0x35)]


def _connected() -> EmulatedMyo:
    m = EmulatedMyo(None)
    m.request(0, emu.OP_CONNECT, struct.pack("<BIII", 0, 2000, 0, 0) + emu.ADDRESS)
    m.events_until(100_000)
    assert m.conn == 1
    return m


def _write(m: EmulatedMyo, t: int, handle: int, data: bytes) -> int:
    m.request(t, emu.OP_WRITE, struct.pack("<HHB", m.conn, handle, 1) + data)
    done = [p for _, code, p in m.events_until(t + 50_000) if code == emu.WRITE_DONE]
    return struct.unpack_from("<HHH", done[-1])[2]


def test_deep_sleep_ends_the_link_until_usb_power():
    m = _connected()
    m.request(200_000, emu.OP_WRITE, struct.pack("<HHB", m.conn, emu.COMMAND_H, 1)
              + bytes((emu.CMD_DEEP_SLEEP, 0)))
    ev = [code for _, code, _ in m.events_until(400_000)]
    assert emu.WRITE_DONE in ev and emu.PERIPHERAL_DISCONNECT in ev
    assert m.deep_sleep and m.conn is None
    m.request(500_000, emu.OP_SCAN, struct.pack("<iB", 2000, 1))
    heard = m.events_until(2_600_000)
    assert not any(code == emu.SCAN_RESULT for _, code, _ in heard)  # not advertising
    m.wake(3_000_000)  # plugged into USB
    m.request(3_000_000, emu.OP_SCAN, struct.pack("<iB", 1000, 1))
    assert any(code == emu.SCAN_RESULT for _, code, _ in m.events_until(4_100_000))


def test_commands_and_attribute_errors():
    m = _connected()
    t = 200_000
    assert _write(m, t, emu.COMMAND_H, bytes((emu.CMD_SET_MODE, 3, 0, 1, 1))) == 0
    assert (m.emg_mode, m.imu_mode, m.classifier_mode) == (0, 1, 1)
    assert _write(m, t, emu.COMMAND_H, bytes((emu.CMD_VIBRATE, 1, 0))) == 0
    assert m.vibrations == 0  # myohw_vibration_none
    assert _write(m, t, emu.COMMAND_H, bytes((emu.CMD_UNLOCK, 1, 1))) == 0  # timed
    assert not m.locked
    m.events_until(t + emu.UNLOCK_TIMED_US + 10_000)
    assert m.locked  # re-locked after the fixed timeout
    t += emu.UNLOCK_TIMED_US + 20_000
    assert _write(m, t, emu.FIRMWARE_H, b"\x00\x00") == emu.E_WRITE_NOT_PERMITTED
    assert _write(m, t, emu.COMMAND_H, b"\x01") == emu.E_INVALID_LENGTH
    assert _write(m, t, 0x1D, b"\x01") == emu.E_INVALID_LENGTH  # a CCCD takes 2 bytes
    t += 100_000
    m.request(t, emu.OP_READ, struct.pack("<HH", m.conn, emu.COMMAND_H))
    done = [p for _, code, p in m.events_until(t + 50_000) if code == emu.READ_DONE]
    t += 100_000
    assert struct.unpack_from("<HHH", done[-1])[2] == emu.E_READ_NOT_PERMITTED
    # IMU data flows at 50 Hz once its CCCD is set
    assert _write(m, t, 0x1D, b"\x01\x00") == 0
    notes = [p for _, code, p in m.events_until(t + 1_100_000)
             if code == emu.NOTIFY_EV and struct.unpack_from("<H", p, 2)[0] == emu.IMU_H]
    assert 45 <= len(notes) <= 55 and all(len(p) == 4 + 20 for p in notes)
