"""The host records a Myo directly with bleak (the real BleakClient over an emulated
radio backend) and decodes with the firmware's decoders: what it gets is exactly what
the armband sent."""

import numpy as np

from core import myo
from hil.bleak_backend import myo_backend_for
from hil.emg_source import Replay
from hil.myo import EmulatedMyo
from host.myo_recorder import record_myo


def test_recorded_samples_are_the_armbands_own(split):
    rec = split.test
    source = Replay(rec.emg[:4000], rec.rate_hz, rec.emg_mode)
    armband = EmulatedMyo(source, firmware=(1, 5, 1970, 2))
    got = record_myo("C0:FF:EE:00:00:01", emg_mode=myo.EMG_RAW, seconds=0.6,
                     backend=myo_backend_for(armband, speed=10.0))
    assert got.firmware == (1, 5, 1970, 2)
    assert got.battery == 0x55
    assert got.bad_payloads == 0
    n = len(got.emg)
    assert n > 1000, n  # ~6 s of armband time at 200 Hz
    assert np.array_equal(got.emg, rec.emg[:n])  # sample for sample, from the first one
    assert armband.commands[0] == bytes((myo.CMD_SLEEP_MODE, 1, 1))  # never sleep, first
    assert armband.commands[1] == myo.set_mode_command(myo.EMG_RAW)
    assert armband.commands[-1] == myo.set_mode_command(0)  # streaming stopped at the end


def test_corrupt_notifications_are_counted_not_recorded(split):
    rec = split.test
    armband = EmulatedMyo(Replay(rec.emg[:4000], rec.rate_hz, rec.emg_mode), seed=3)
    armband.corrupt_p = 0.2
    got = record_myo("C0:FF:EE:00:00:01", seconds=0.4, backend=myo_backend_for(armband, 10.0))
    assert got.bad_payloads > 10
    assert got.bad_payloads == armband.corrupted_delivered  # every one that arrived
    assert len(got.emg) % 2 == 0
    assert len(got.arrival_s) == len(got.emg)  # bad payloads shift no later row's time
