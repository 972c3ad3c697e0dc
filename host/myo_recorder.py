"""Record a Myo armband directly over BLE with bleak: the paper's experiment without the
orthosis (a PC, an armband, cues). Payloads are decoded by the firmware's own decoders.
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field

import numpy as np

from host.firmware import use_firmware

use_firmware()
from core import myo  # noqa: E402

_STANDARD = "0000{:04x}-0000-1000-8000-00805f9b34fb"


def uuid(short: int) -> str:
    return myo.UUID_BASE % short


@dataclass
class MyoRecording:
    emg: np.ndarray  # (n, 8) int: raw samples (mode 0x03) or envelopes (mode 0x01)
    emg_mode: int
    rate_hz: float
    firmware: tuple[int, int, int, int]
    battery: int
    bad_payloads: int
    arrival_s: list[float] = field(default_factory=list)  # per row: time.monotonic() it came


async def _record(address: str, emg_mode: int, seconds: float, backend: type | None,
                  streaming: threading.Event | None = None) -> MyoRecording:
    from bleak import BleakClient

    rows: list[list[int]] = []
    arrivals: list[float] = []
    bad = 0
    first, second = [0] * 8, [0] * 8
    loop = asyncio.get_running_loop()

    def on_emg(_char: object, data: bytearray) -> None:
        nonlocal bad
        now = loop.time()
        if emg_mode == myo.EMG_RAW:
            if myo.decode_raw(data, len(data), first, second):
                bad += 1
                return
            rows.append(list(first))
            rows.append(list(second))
            arrivals.extend((now, now))
        else:
            if myo.decode_filtered(data, len(data), first):
                bad += 1
                return
            rows.append(list(first))
            arrivals.append(now)

    async with BleakClient(address, backend=backend) as client:
        fw = await client.read_gatt_char(uuid(myo.FIRMWARE_CHAR))
        battery = await client.read_gatt_char(_STANDARD.format(0x2A19))
        cmd = uuid(myo.COMMAND_CHAR)
        await client.write_gatt_char(cmd, bytes((myo.CMD_SLEEP_MODE, 1, 1)), response=True)
        chars = [uuid(c) for c in myo.EMG_CHARS] if emg_mode == myo.EMG_RAW \
            else [uuid(myo.FV_CHAR)]
        for c in chars:  # subscribe first: no sample lost once the mode is set
            await client.start_notify(c, on_emg)
        await client.write_gatt_char(cmd, myo.set_mode_command(emg_mode), response=True)
        if streaming is not None:
            streaming.set()  # the cues may start: the armband is connected and streaming
        await asyncio.sleep(seconds)
        await client.write_gatt_char(cmd, myo.set_mode_command(0), response=True)
    fw4 = tuple(int.from_bytes(fw[i:i + 2], "little") for i in range(0, 8, 2))
    return MyoRecording(
        emg=np.asarray(rows, dtype=np.int64).reshape(-1, 8), emg_mode=emg_mode,
        rate_hz=float(myo.rate_hz(emg_mode)), firmware=fw4,  # type: ignore[arg-type]
        battery=battery[0] if battery else -1, bad_payloads=bad, arrival_s=arrivals)


def record_myo(address: str, *, emg_mode: int = myo.EMG_RAW, seconds: float = 45.0,
               backend: type | None = None, streaming: threading.Event | None = None
               ) -> MyoRecording:
    """Connect, never-sleep, subscribe, set the EMG mode, record `seconds`, stop.
    `streaming` is set once the armband streams (the caller's cue to start the cues)."""
    if emg_mode not in (myo.EMG_RAW, myo.EMG_FILTERED):
        raise ValueError(f"EMG mode must be 0x01 or 0x03, not {emg_mode:#x}")
    return asyncio.run(_record(address, emg_mode, seconds, backend, streaming))
