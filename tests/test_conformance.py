"""The emulator held to tests and clients that others wrote: MicroPython's own
multi-instance Bluetooth tests against the emulated `bluetooth` module (two instances on
the emulated radio), and a third-party Myo client from the package index (pymyo, over
bleak), unmodified, against the emulated armband through the project's bleak backend."""

from __future__ import annotations

import asyncio

import numpy as np
import pymyo
import pytest
from pymyo.types import (
    ClassifierMode,
    EmgMode,
    ImuMode,
    SleepMode,
    UnlockType,
    VibrationType,
)

from core import features
from hil import conformance
from hil import myo as emu
from hil.bleak_backend import myo_backend_for
from hil.emg_source import Replay
from hil.myo import EmulatedMyo

ADDRESS = "C0:FF:EE:00:00:01"


def test_micropython_bluetooth_tests_pass_against_the_emulated_module(tmp_path):
    results = conformance.run(out=tmp_path)
    assert {r.test for r in results} == set(conformance.EXPECTED)
    bad = [r for r in results if not r.ok]
    assert not bad, "\n\n".join(f"{r.test}: expected {r.want}, got {r.got}\n{r.detail}"
                                for r in bad)
    required = {"ble_gap_connect", "ble_characteristic", "ble_descriptor",
                "ble_gattc_discover_services", "ble_subscribe", "ble_gatt_data_transfer",
                "ble_mtu", "ble_irq_calls"}  # what issue 15 asks for at least
    assert required <= {r.test for r in results if r.got == "pass"}


class _Session:
    """What pymyo handed its callbacks, in arrival order."""

    def __init__(self) -> None:
        self.emg: list[tuple[int, ...]] = []
        self.fv: list[tuple[int, ...]] = []
        self.imu: list[tuple] = []
        self.taps: list[tuple[int, int]] = []
        self.locks: list[bool] = []
        self.poses: list[int] = []


async def _pymyo_session(armband: EmulatedMyo, emg_mode: EmgMode, seconds: float,
                         speed: float) -> tuple[_Session, dict]:
    got = _Session()
    facts: dict = {}
    backend = myo_backend_for(armband, speed=speed)
    async with pymyo.Myo(ADDRESS, backend=backend) as m:  # its connect subscribes to all
        m.on_emg(lambda pair: got.emg.extend(pair))
        m.on_emg_smooth(lambda values: got.fv.append(tuple(values)))
        m.on_imu(lambda q, acc, gyro: got.imu.append((tuple(q), acc, gyro)))
        m.on_tap(lambda direction, count: got.taps.append((direction, count)))
        m.on_lock(lambda locked: got.locks.append(locked))
        m.on_pose(lambda pose: got.poses.append(int(pose)))
        facts["firmware"] = await m.firmware_version
        facts["info"] = await m.info
        facts["battery"] = await m.battery
        await m.set_sleep_mode(SleepMode.NEVER_SLEEP)
        await m.set_led_colors((0, 255, 255), (255, 0, 255))
        await m.vibrate(VibrationType.SHORT)
        await m.vibrate2((100, 128), (200, 255))
        await m.set_mode(emg_mode=emg_mode, imu_mode=ImuMode.ALL,
                         classifier_mode=ClassifierMode.ENABLED)
        await m.unlock(UnlockType.HOLD)
        await m.user_action()
        await asyncio.sleep(0.05)
        with armband.lock:  # the wearer taps the armband, the classifier sees a fist
            armband.tap(armband.clock_us, direction=1, count=2)
            armband.pose(armband.clock_us, 0x0001)
        await asyncio.sleep(seconds)
        await m.set_mode(emg_mode=EmgMode.NONE, imu_mode=ImuMode.NONE,
                         classifier_mode=ClassifierMode.DISABLED)
        try:
            await m.name  # the GAP service is bluetoothd's: BlueZ exports none of it
            facts["name"] = "readable"
        except Exception as e:  # noqa: BLE001  (what pymyo lets through)
            facts["name"] = type(e).__name__
    return got, facts


@pytest.mark.parametrize("mode", ["raw", "fv"])
def test_pymyo_streams_exactly_the_recording(split, mode):
    """pymyo 2.2.3 from the package index, unmodified, on bleak's BleakClient with the
    project's backend over the emulated radio: its connect (discovery, subscribing to
    IMU, motion, classifier, FV and the four EMG characteristics by UUID), its own
    set-up commands (never sleep, LED, vibrate, extended vibrate, set mode with IMU and
    classifier, unlock, user action), then streaming: every EMG sample it hands its
    callback is the recording's, in order, from the first one."""
    rec = split.test
    if mode == "raw":
        source = Replay(rec.emg[:4000], rec.rate_hz, rec.emg_mode)
        emg_mode, want = EmgMode.EMG_RAW, rec.emg[:4000]
    else:  # 50 Hz envelopes (EMG mode 0x01, as the paper's lab recorded)
        frames, _ = features.raw_to_frames(rec.emg[:8000].tolist())
        env = np.clip(np.asarray(frames), 0, 0xFFFF)
        source = Replay(env, 50.0, emu.EMG_FILTERED)
        emg_mode, want = EmgMode.SMOOTH, env
    armband = EmulatedMyo(source, firmware=(1, 5, 1970, 2))
    got, facts = asyncio.run(_pymyo_session(armband, emg_mode, seconds=0.8, speed=10.0))

    samples = np.asarray(got.emg if mode == "raw" else got.fv)
    n = len(samples)
    assert n > (1000 if mode == "raw" else 250), n  # ~8 s of armband time
    assert np.array_equal(samples, want[:n])
    assert (got.fv if mode == "raw" else got.emg) == []  # only the mode asked for
    # its set-up reached the armband as myohw.h commands, and did what they say
    assert armband.commands[0] == bytes((emu.CMD_SLEEP_MODE, 1, 1))
    assert armband.led == (bytes((0, 255, 255)), bytes((255, 0, 255)))
    assert armband.vibrate2_steps == [(100, 128), (200, 255), (0, 0), (0, 0), (0, 0), (0, 0)]
    assert armband.vibrations == 2 and armband.user_actions == 1
    assert armband.commands[-1] == bytes((emu.CMD_SET_MODE, 3, 0, 0, 0))
    assert facts["firmware"] == (1, 5, 1970, 2)
    assert facts["battery"] == 0x55
    assert facts["info"].unlock_pose == pymyo.types.Pose.DOUBLE_TAP
    assert facts["name"] == "BleakCharacteristicNotFoundError"
    # IMU at 50 Hz: unit quaternion, 1 g along z, 10 deg/s about z
    assert len(got.imu) > 300
    q, acc, gyro = got.imu[-1]
    assert abs(sum(c * c for c in q) - 1) < 1e-3
    assert acc == (0.0, 0.0, 1.0) and gyro == (0.0, 0.0, 10.0)
    assert got.taps == [(1, 2)] and got.poses == [0x0001]
    assert got.locks == [False]  # unlock(HOLD) with the classifier on: one unlocked event
