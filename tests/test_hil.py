"""Hardware-in-loop: the flashed firmware (compiled .mpy, emulated board) in the real
MicroPython unix port at the profile's heap, closed loop with the emulated plant.

Time bounds below are the device's own virtual time, not wall-clock time.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from core import faults, profiles
from hil import demo
from hil import myo as emu_myo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from host import eventlog
from host import flash as hflash
from host import package as hpackage

PERIOD_US = 10_000  # control period at the default 100 Hz
STROKE = 20.0


def press(rig: Rig) -> None:
    rig.plant.button = True


def release(rig: Rig) -> None:
    rig.plant.button = False


def decided(res: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """(time the firmware set each duty, duty). Row i of the trace holds the duty applied
    up to its t_us, which the firmware chose at the previous row's time."""
    tr = res.trace
    return tr["t_us"][:-1], tr["duty"][1:]


def first_release_at_or_after(res: RunResult, t_us: float) -> float:
    t, duty = decided(res)
    idx = np.where((t >= t_us) & (duty <= 0))[0]
    assert len(idx), "never released"
    return float(t[idx[0]])


def retracting_before(res: RunResult, t_us: float) -> bool:
    t, duty = decided(res)
    return bool(duty[t < t_us][-1] > 0)


def log_times(res: RunResult, word: str, code: str) -> list[float]:
    """Device-time (us) of every log line `word code`."""
    return [r.t_ms * 1000.0 for r in eventlog.records(res.console)
            if r.code == word and r.word == code]


def first_conversion_above(res: RunResult, newtons: float, after_us: float) -> float:
    """Time of the first HX711 conversion after `after_us` reading above `newtons`."""
    c = res.conversions
    tare = [ln for ln in res.console if " TARE " in ln][0]
    offset = int(tare.split("offset=")[1])
    force = (c["counts"] - offset) / PlantParams().counts_per_n
    idx = np.where((c["t_us"] >= after_us) & (force > newtons))[0]
    assert len(idx), f"no conversion above {newtons} N"
    return float(c["t_us"][idx[0]])


def conversion_after(t_us: float, period: int = 12_500) -> float:
    return float(-(-t_us // period) * period)


def test_step_response_settles_without_overshoot(make_flash):
    """Button step to the full 20 mm stroke against a MAS-2 hand: slew-limited by the
    motor under load; overshoot below 0.5 mm (2.5 %), inside +-2 % within 3.5 s."""
    rig = Rig(make_flash("button"), Plant(PlantParams(spasticity=2.0), seed=1))
    rig.at(1.0, press)
    res = rig.run(6.0)
    t = res.trace["t_us"] / 1e6
    x = res.trace["x_mm"]
    after = t > 1.0
    assert x[after].max() - STROKE < 0.5
    outside = np.where(after & (np.abs(x - STROKE) > 0.02 * STROKE))[0]
    assert t[outside[-1]] - 1.0 < 3.5
    assert abs(x[-1] - STROKE) < 0.4
    assert res.returncode == 0


def test_button_sequence_hold_retracts_release_releases_at_once(make_flash):
    rig = Rig(make_flash("button"), Plant(PlantParams(), seed=2))
    for t_on, t_off in ((1.0, 4.5), (6.5, 7.5), (9.0, 12.5)):
        rig.at(t_on, press)
        rig.at(t_off, release)
    res = rig.run(15.0)
    t, duty = decided(res)
    x = res.trace["x_mm"]
    tt = res.trace["t_us"]
    for t_on, t_off in ((1.0, 4.5), (6.5, 7.5), (9.0, 12.5)):
        on, off = t_on * 1e6, t_off * 1e6
        assert first_release_at_or_after(res, off) - off <= PERIOD_US
        assert duty[(t > on + 2 * PERIOD_US) & (t < off)].min() > 0 or t_off - t_on < 1.5
    assert x[(tt > 4.0e6) & (tt < 4.5e6)].min() > 0.95 * STROKE  # fully open while held
    assert 2.0 < x[(tt > 7.4e6) & (tt < 7.5e6)].max() < 0.95 * STROKE  # short press: partway
    assert x[(tt > 14.5e6)].max() < 0.5  # released: home, motor off
    assert duty[t > 14.5e6].max() == 0 and duty[t > 14.5e6].min() == 0


def _hold_then(make_flash, fault_at: float, inject, duration: float = 5.0, **cfg):
    rig = Rig(make_flash("button", **cfg), Plant(PlantParams(), seed=3))
    rig.at(1.0, press)
    rig.at(fault_at, inject)
    return rig


def test_soft_force_limit_stops_retraction_without_fault(make_flash):
    rig = _hold_then(make_flash, 2.0, lambda r: r.plant.force_spike(60.0, 300_000))
    res = rig.run(3.0)
    observable = first_conversion_above(res, 60.0, 2.0e6)  # force_soft_n
    assert retracting_before(res, observable)
    t, duty = decided(res)
    stop = t[(t >= observable) & (duty <= 0)][0]
    assert stop - observable <= PERIOD_US
    assert duty[(t >= stop) & (t < 2.25e6)].min() == 0  # held, not released: no fault
    assert not log_times(res, "FAULT", "FORCE_HARD")


def test_force_spike_hard_limit_releases_within_one_period(make_flash):
    rig = _hold_then(make_flash, 2.0, lambda r: r.plant.force_spike(90.0, 300_000))
    rig.at(3.0, release)
    rig.at(4.0, press)
    res = rig.run(5.5)
    observable = first_conversion_above(res, 75.0, 2.0e6)  # force_hard_n
    t, duty = decided(res)
    assert duty[t < observable][-1] >= 0  # holding (the soft limit already stopped it)
    extend = t[(t >= observable) & (duty < 0)][0]
    assert extend - observable <= PERIOD_US  # the hard limit releases at once
    assert log_times(res, "FAULT", "FORCE_HARD")
    assert duty[(t > observable) & (t < 3.0e6)].max() <= 0  # button still held: no resume
    assert duty[(t > 4.1e6)].max() > 0  # cleared, released, pressed again: works again


def test_loadcell_silent_goes_safe_and_resumes_after_it_answers(make_flash):
    rig = _hold_then(make_flash, 2.0, lambda r: r.plant.loadcell_fault("silent"))
    rig.at(3.0, lambda r: r.plant.loadcell_fault(None))
    rig.at(3.0, release)
    rig.at(4.5, press)
    res = rig.run(6.0)
    c = res.conversions
    last_delivered = c["delivered_us"][c["delivered_us"] <= 2.0e6].max()
    observable = last_delivered + 60_000  # loadcell_timeout_ms
    assert retracting_before(res, observable)
    assert first_release_at_or_after(res, observable) - observable <= PERIOD_US
    assert log_times(res, "FAULT", "LOADCELL_SILENT")
    assert log_times(res, "CLEAR", "LOADCELL_SILENT")
    t, duty = decided(res)
    assert duty[(t > 4.6e6)].max() > 0


def test_loadcell_saturated_is_a_range_fault(make_flash):
    rig = _hold_then(make_flash, 2.0, lambda r: r.plant.loadcell_fault("saturated"))
    res = rig.run(3.0)
    observable = conversion_after(2.0e6)
    assert first_release_at_or_after(res, observable) - observable <= PERIOD_US
    assert log_times(res, "FAULT", "LOADCELL_RANGE")
    t, duty = decided(res)
    assert duty[t > observable + PERIOD_US].max() <= 0


def test_stall_detected_and_released(make_flash):
    rig = _hold_then(make_flash, 1.5, lambda r: r.plant.motor_stall(True))
    rig.at(2.5, lambda r: r.plant.motor_stall(False))
    res = rig.run(4.0)
    assert retracting_before(res, 1.5e6 + 300_000)
    # observable once the jam has lasted stall_ms, measured from two encoder reads
    observable = 1.5e6 + 300_000 + 2 * PERIOD_US
    assert log_times(res, "FAULT", "STALL")
    assert first_release_at_or_after(res, observable) - observable <= PERIOD_US
    t, duty = decided(res)
    assert duty[(t > observable + PERIOD_US) & (t < 4.0e6)].max() <= 0  # held: no resume


@pytest.fixture
def emg_rig(make_flash, split):
    def make(**cfg) -> Rig:
        rec = split.test
        replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
        rig = Rig(make_flash("emg", **cfg), Plant(PlantParams(), seed=4), replay)
        rig.effort = demo._effort_from(rec, replay)
        return rig
    return make


def test_replayed_stream_opens_and_closes_the_hand(emg_rig, split):
    rig = emg_rig()
    res = rig.run(demo.BOOT_TO_STREAM_S + 30.0)
    tel = res.telemetry
    cmd = tel["command"].astype(int)
    gt = demo.ground_truth(split.test, rig.replay.t0_us, tel["t_us"])
    x_at = np.interp(tel["t_us"], res.trace["t_us"], res.trace["x_mm"])
    changes = np.flatnonzero(np.diff(cmd))
    assert len(changes) >= 4, "the stream should drive several open/close cycles"
    # closed loop: after every command the tendon gets there before the next one
    bounds = list(changes + 1) + [len(cmd)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if tel["t_us"][b - 1] - tel["t_us"][a] < 3.0e6:
            continue
        end = x_at[b - 1]
        assert end > 0.9 * STROKE if cmd[a] == 1 else end < 0.5, (a, cmd[a], end)
    assert np.mean(cmd == gt) > 0.5  # sanity: commands follow the recording, not noise
    assert res.returncode == 0
    # the features the device reports are the host's own feature frames, value for value
    from host import train
    X = train.frames(split.test).X
    reported = np.stack([tel[f"e{i}"] for i in range(8)], axis=1).astype(int)
    assert np.array_equal(reported, X[: len(reported)])


def _silence(r: Rig) -> None:
    r.myo.drop_p = 1.0  # link up, notifications lost
    r.last_before_silence = r.myo.last_sent_us


def _unsilence(r: Rig) -> None:
    r.myo.drop_p = 0.0


def _garble(r: Rig) -> None:
    r.myo.corrupt_p = 1.0  # link up, every payload truncated or oversized
    r.last_before_silence = r.myo.last_sent_us


def _ungarble(r: Rig) -> None:
    r.myo.corrupt_p = 0.0


MYO_FAULTS = {
    # kind: (inject, restore, fault observable at the cut itself?)
    "silent": (_silence, _unsilence, False),
    "corrupt": (_garble, _ungarble, False),
    "disconnect": (lambda r: r.myo.disconnect(r.plant.t_us), lambda r: None, True),
    "sleep": (lambda r: r.myo.sleep(r.plant.t_us), lambda r: r.myo.wake(r.plant.t_us), True),
    "new-firmware": (lambda r: r.myo.sleep(r.plant.t_us),
                     lambda r: r.myo.wake(r.plant.t_us, firmware=(1, 7, 0, 2)), True),
}


@pytest.mark.parametrize("interval_us", [None, 45_000], ids=["15ms", "45ms-bursts"])
@pytest.mark.parametrize("kind", sorted(MYO_FAULTS))
def test_myo_fault_releases_then_waits_for_settle_and_close(emg_rig, split, kind,
                                                            interval_us):
    """Link loss or silent EMG while the hand is held open: the tendon releases within
    one control period of the fault being observable (a disconnect at once, silence after
    emg_timeout_ms) and always within 100 ms of the fault; EMG control resumes only after
    frames flowed for the settling time and the user's intent was CLOSE. With the
    interval the firmware asks for (15 ms) and with NimBLE's 45 ms, whose notifications
    come in bursts of four or five."""
    inject, restore, immediate = MYO_FAULTS[kind]
    rig = emg_rig()
    rig.myo.interval_us = interval_us
    rec = split.test
    opens = np.flatnonzero(np.diff((rec.intent == 1).astype(int)) == 1)
    t_cut = demo.BOOT_TO_STREAM_S + (opens[1] + 1) / rec.rate_hz + 3.0  # mid-open
    rig.at(t_cut, inject)
    rig.at(t_cut + 1.0, restore)
    res = rig.run(t_cut + 8.0)
    cut_us = t_cut * 1e6
    tel_t = res.telemetry["t_us"]
    # silence is observable emg_timeout_ms after the last notification that got through
    observable = cut_us if immediate else rig.last_before_silence + 100_000
    t, duty = decided(res)
    x_cut = np.interp(cut_us, res.trace["t_us"], res.trace["x_mm"])
    assert x_cut > 0.5 * STROKE and duty[t < cut_us][-1] >= 0  # open when the fault hits
    extend = t[(t >= observable) & (duty < 0)][0]
    assert extend - observable <= PERIOD_US
    # the last frame before silence may arrive one connection interval after it began
    assert extend - cut_us <= 100_000 + (interval_us or 15_000) + PERIOD_US
    fault = log_times(res, "FAULT", "EMG_TIMEOUT")
    assert any(0 <= f - observable <= PERIOD_US for f in fault), (fault, observable)
    clear = [c for c in log_times(res, "CLEAR", "EMG_TIMEOUT") if c > cut_us]
    resumed = tel_t[tel_t > observable + PERIOD_US].min()  # frames flow again
    assert clear and clear[0] - resumed >= 500_000 - 20_000  # emg_settle_ms
    armed = [a for a in log_times(res, "ARMED", "resuming") if a > clear[0]]
    assert armed, "EMG control resumed"
    tel = res.telemetry
    k = np.searchsorted(tel["t_us"], armed[0], side="right")  # the frames that step had
    assert tel["command"][max(k - 1, 0)] == 0  # resumed on CLOSE, never straight into open
    if kind == "new-firmware":
        assert any("firmware 1.7.0" in ln for ln in res.console)
    if kind == "corrupt":
        assert [ln for ln in res.console if ln.split()[2:3] == ["BAD_PAYLOAD"]]


def test_reconnect_backoff_is_bounded_and_each_link_is_set_up_fully(emg_rig):
    """Armband away for 20 s: the central keeps retrying its armband directly, never more
    than 4 s apart, and is back within one backoff period of the armband's return; every
    connection sets never-sleep and the EMG mode, subscribes, reads the battery and
    vibrates once."""
    rig = emg_rig()
    rig.at(5.0, lambda r: r.myo.sleep(r.plant.t_us))
    rig.at(25.0, lambda r: r.myo.wake(r.plant.t_us))
    res = rig.run(32.0)
    retries = [r.t_ms for r in eventlog.records(res.console) if " retry in " in r.text]
    gaps = np.diff([t for t in retries if 5000 <= t <= 25000])
    assert len(gaps) >= 3 and gaps.max() <= 4000 + 2100  # backoff cap + connect timeout
    back = [r.t_ms for r in eventlog.records(res.console) if "streaming EMG" in r.text]
    assert len(back) == 2 and back[1] - 25000 <= 4000 + 2100 + 500
    assert rig.myo.vibrations == 2
    assert rig.myo.commands.count(bytes((0x09, 1, 1))) == 2
    assert rig.myo.scans == 1  # reconnects go to this armband, never to a scan's first find
    assert any("battery 85%" in ln for ln in res.console)


def test_corrupt_payloads_are_dropped_counted_and_never_move(emg_rig):
    rig = emg_rig()
    rig.myo.corrupt_p = 1.0  # every notification truncated or oversized
    res = rig.run(4.0)
    assert res.returncode == 0
    assert rig.myo.corrupted > 100
    assert [ln for ln in res.console if ln.split()[2:3] == ["BAD_PAYLOAD"]]
    assert res.trace["duty"].max() <= 0
    assert res.trace["x_mm"].max() < 0.1
    assert len(res.telemetry) == 0  # no frame was made from garbage


def test_missing_model_means_button_only_and_no_motion(make_flash, split):
    rec = split.test
    rig = Rig(make_flash("emg", with_package=False), Plant(PlantParams(), seed=6),
              Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    res = rig.run(12.0)
    assert any("model refused: no model package" in ln for ln in res.console)
    assert res.trace["duty"].max() <= 0
    assert (res.telemetry["faults"].astype(int) & faults.MODEL).all()


@pytest.mark.parametrize("damage", ["flip", "truncate", "truncate-consistent"])
def test_corrupt_model_refused(make_flash, package, damage, split):
    """The package on the device's flash goes bad after it was installed (the installer
    itself refuses bad packages): the device refuses it at boot and never moves."""
    flash = make_flash("emg")
    installed = flash / "package"
    manifest = json.loads((installed / "manifest.json").read_text())
    entry = {"compact": "forest.bin"}.get(manifest["backend"], "model.mpy")  # what it ships
    blob = (installed / entry).read_bytes()
    if damage == "flip":
        blob = blob[:100] + bytes([blob[100] ^ 0xFF]) + blob[101:]
    else:
        blob = blob[: len(blob) // 2]
    (installed / entry).write_bytes(blob)
    if damage == "truncate-consistent":  # checksum matches: the import itself must fail
        import hashlib  # (a host bug, signed as the clinic signs: the key cannot tell)
        manifest["files"][entry] = {"bytes": len(blob),
                                    "sha256": hashlib.sha256(blob).hexdigest()}
        (installed / "manifest.json").write_text(json.dumps(manifest))
        hpackage.sign(installed, hflash.emulated_key(flash),
                      counter=manifest["package_counter"])
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=7), Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    res = rig.run(8.0)
    refused = [ln for ln in res.console if "model refused" in ln]
    assert refused, res.console[:10]
    if damage == "truncate-consistent":  # m2cgen's import, or the forest's own checks
        assert any(w in refused[0] for w in ("import failed", "self-test failed",
                                              "forest refused"))
    else:
        assert "checksum" in refused[0]
    assert res.trace["duty"].max() <= 0
    assert res.returncode == 0


@pytest.mark.parametrize("profile", ["esp32s3"])
def test_heap_peak_reported_within_budget(emg_rig, profile):
    rig = emg_rig()
    res = rig.run(demo.BOOT_TO_STREAM_S + 20.0)
    budget = profiles.PROFILES[profile]["heap"]
    assert res.heap_peak is not None and res.heap_peak > 0
    assert res.heap_peak <= budget
    assert res.heap_hw <= budget
    assert not any("MemoryError" in ln for ln in res.console)


def test_heap_over_budget_is_caught(emg_rig):
    """The same run in a heap too small for app + model must fail loudly, not pass: the
    MemoryError escapes main.py, which resets the board (on a real one the REPL would
    take over), again at every boot, and the motor is never driven."""
    rig = emg_rig()
    rig.heap = "32K"  # the frozen 32-bit build runs app + model down to about 48K
    res = rig.run(3.0)
    resets = [ln for ln in res.console if ln.startswith("RESET after MemoryError")]
    assert len(resets) >= 2 and len(res.boots) == len(resets), res.console[:6]
    assert [why for _, why in res.resets] == ["reset"] * len(resets)
    assert res.trace["duty"].max() <= 0
    assert not len(res.telemetry)


def test_filtered_mode_0x01_streams_at_50_hz(make_flash, split):
    """EMG mode 0x01: the central subscribes to 0x0104 only and the device takes the
    armband's 50 Hz envelopes as they are (here: envelopes made from the recording)."""
    from core import features

    rec = split.test
    frames, _ = features.raw_to_frames(rec.emg[:6000].tolist())
    env = np.clip(np.asarray(frames), 0, 0xFFFF)
    rig = Rig(make_flash("button", with_package=False, emg_mode=0x01),
              Plant(PlantParams(), seed=10), Replay(env, 50.0, 0x01))
    res = rig.run(10.0)
    assert rig.myo.emg_mode == 0x01
    assert rig.myo.subscribed() == [emu_myo.FV_H]
    tel = res.telemetry
    t = tel["t_us"] / 1e6
    assert abs(len(t) / (t[-1] - t[0]) - 50.0) < 1.0
    assert not any("BAD_PAYLOAD" in ln for ln in res.console)
    assert np.all(np.diff(tel["frame"]) == 1)


def _children_running(exe) -> list[int]:
    """This process's children that run the program exe."""
    import glob
    import os

    pids: list[int] = []
    for path in glob.glob("/proc/self/task/*/children"):
        with open(path) as f:
            for pid in f.read().split():
                try:
                    if os.path.realpath(f"/proc/{pid}/exe") == os.path.realpath(exe):
                        pids.append(int(pid))
                except OSError:
                    pass
    return pids


@pytest.mark.parametrize("paced", [False, True])
def test_rig_and_firmware_share_one_cpu_while_unpaced(make_flash, paced):
    """Lockstep: an unpaced run puts the rig's thread and the firmware on the CPU the rig
    was on (a wake-up across CPUs costs more than a step here) and gives the thread its
    CPUs back after; a paced run (a host watching in real time) is left to the scheduler."""
    import os

    before = os.sched_getaffinity(0)
    if len(before) < 2:
        pytest.skip("one CPU: nothing to pin")
    seen: list[tuple[set[int], list[set[int]]]] = []
    rig = Rig(make_flash("button"), Plant(PlantParams(), seed=1),
              max_speed=20.0 if paced else None)
    others = set(_children_running(rig.micropython))  # other tests' rigs still running

    def look(rig: Rig) -> None:
        pids = [p for p in _children_running(rig.micropython) if p not in others]
        seen.append((os.sched_getaffinity(0), [os.sched_getaffinity(pid) for pid in pids]))

    rig.at(0.5, look)
    res = rig.run(1.0)
    assert res.returncode == 0 and len(seen) == 1
    mine, theirs = seen[0]
    assert theirs, "the firmware process is a child of the rig"
    if paced:
        assert mine == before and all(m == before for m in theirs)
    else:
        assert len(mine) == 1 and all(m == mine for m in theirs)
    assert os.sched_getaffinity(0) == before


def test_rigs_at_once_take_a_cpu_each(make_flash):
    """Two unpaced runs at the same time (two tests, two terminals) claim different CPUs:
    pinned to the same one, they shared it while the other idled (REVIEW helper-23)."""
    import os
    import threading

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: nothing to pin")
    both = threading.Barrier(2, timeout=60)
    seen: list[set[int]] = []

    def look(rig: Rig) -> None:
        both.wait()  # the two runs overlap here
        seen.append(os.sched_getaffinity(0))
        both.wait()

    rigs = [Rig(make_flash("button"), Plant(PlantParams(), seed=k)) for k in (1, 2)]
    for rig in rigs:
        rig.at(0.5, look)
    out: list[RunResult] = []
    runners = [threading.Thread(target=lambda r=r: out.append(r.run(1.0))) for r in rigs]
    for t in runners:
        t.start()
    for t in runners:
        t.join(timeout=120)
    assert len(out) == 2 and all(r.returncode == 0 for r in out)
    # a CPU another rig holds (a background test's) leaves one of them unpinned
    pinned = [m for m in seen if len(m) == 1]
    assert len(seen) == 2 and pinned and len(pinned) == len({min(m) for m in pinned}), seen


def test_a_claimed_cpu_is_not_claimed_again():
    """The claim itself (deterministic): a thread that has just left the CPU it claimed
    and still holds the claim is given the other CPU, or none, never the same one."""
    import os

    from hil import rig as rig_mod

    before = os.sched_getaffinity(0)
    first = rig_mod._pin_to_a_free_cpu()
    if first is None:
        pytest.skip("one CPU, or every CPU claimed by another run")
    cpu = os.sched_getaffinity(0)
    os.sched_setaffinity(0, first[0])  # the mask back, the claim still held
    try:
        second = rig_mod._pin_to_a_free_cpu()
        if second is not None:
            try:
                assert os.sched_getaffinity(0) != cpu, (cpu, os.sched_getaffinity(0))
            finally:
                os.sched_setaffinity(0, second[0])
                os.close(second[1])
    finally:
        os.close(first[1])
    assert os.sched_getaffinity(0) == before
