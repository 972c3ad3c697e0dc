"""Standalone wearable operation, hardware in the loop, no host at all (no serial port
opened, nobody on the BLE host link): power on, the device finds its Myo, loads its
package, calibrates the stroke against the hand, runs EMG control through pick and
place; the Myo drops out mid-grasp and comes back; the button overrides EMG; power is cut
and restored (twice) and the device comes back to the same state with its event log
intact.

Times are the device's virtual time (plant clock), never wall-clock time.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from core import calibrate, config
from hil import demo
from hil.emg_source import Replay
from hil.myo import ADDRESS
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from host import eventlog
from host.flash import install_emulated

PERIOD_US = 10_000
WIDTH_MM = 5.0  # the object picked and placed: fits a hand opened past ~6 mm
DEFAULT_STROKE = 20.0  # what the flash holds before calibration


def _flash(folder: Path, image: Path, package: Path | None, params: PlantParams, **cfg) -> Path:
    conf = demo.device_config(params, stroke_mm=DEFAULT_STROKE)
    conf.update(cfg)
    return install_emulated(image, folder, package, conf)


def decided(res: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """(time the firmware set each duty, duty), as tests/test_hil.py."""
    tr = res.trace
    return tr["t_us"][:-1], tr["duty"][1:]


def x_at(res: RunResult, t_us: float) -> float:
    return float(np.interp(t_us, res.trace["t_us"], res.trace["x_mm"]))


def boot_log(res: RunResult, boot: int, word: str, code: str = "") -> list[tuple[float, str]]:
    """(plant time in us, line) of every log line `word [code]` of one power-on: each
    boot's clock starts at 0 at its power-on (RunResult.boots)."""
    t0 = res.boots[boot].t0_us
    out = []
    for ln in res.boot_console(boot):
        r = eventlog.parse(ln)
        if r is not None and r.code == word and (not code or r.word == code):
            out.append((t0 + r.t_ms * 1000.0, ln))
    return out


def stroke_of(res: RunResult) -> float:
    lines = [ln for ln in res.console if " CALIBRATE stroke=" in ln]
    assert len(lines) == 1, res.console
    return float(re.search(r"stroke=([\d.]+) mm", lines[0]).group(1))


# calibration against the emulated hand -----------------------------------------------

def _calibrate(tmp: Path, image: Path, params: PlantParams, seed: int) -> tuple[RunResult, Path]:
    flash = _flash(tmp, image, None, params, mode="button", calibrate_at_boot=True)
    rig = Rig(flash, Plant(params, seed=seed))
    return rig.run(6.0), flash


def _static_x(params: PlantParams, force_n: float) -> float:
    """Tendon position where a quasi-static hand pulls back with force_n (hil/plant.py:
    F_t = (F_tone + k_h x) / (1 + k_h / k_s))."""
    kh, ks = params.hand_k_n_per_mm, params.tendon_k_n_per_mm
    return ((1 + kh / ks) * force_n - params.tone_n) / kh


def test_calibrated_stroke_follows_the_hand_and_is_reproducible(tmp_path, image):
    force = config.DEFAULTS["calib_force_n"]
    runs = {}
    for name, params, seed in (("a", PlantParams(), 1), ("b", PlantParams(), 2),
                               ("stiff", PlantParams(hand_k_n_per_mm=4.0), 1),
                               ("spastic", PlantParams(spasticity=4.0), 1)):
        res, flash = _calibrate(tmp_path / name, image, params, seed)
        stroke = stroke_of(res)
        expect = _static_x(params, force) - calibrate.MARGIN_MM
        assert abs(stroke - expect) <= 0.5, (name, stroke, expect)  # plausible: the hand's
        saved = json.loads((flash / "config.json").read_text())
        assert saved["stroke_mm"] == stroke and saved["calibrate_at_boot"] is False
        tr = res.trace
        assert tr["duty"].max() == config.DEFAULTS["calib_duty"]  # slow, never full duty
        assert tr["tension_n"].max() < force + 2.0  # stopped at the force, far from 60 N
        assert tr["x_mm"][-1] < 0.5 and tr["duty"][-1] == 0  # released home, motor off
        assert res.returncode == 0
        runs[name] = stroke
    # same hand, other noise and HX711 phase: the same stroke to one 0.1 mm step
    assert abs(runs["a"] - runs["b"]) <= 0.1 + 1e-9
    assert runs["stiff"] < runs["a"] - 2.0 and runs["spastic"] < runs["a"] - 1.5
    assert 8.0 <= runs["a"] <= 14.0  # the default hand (MAS 2): about 11 mm


# the whole standalone day ---------------------------------------------------------------

# plant times (s); the replayed stream (split.test) says OPEN over ~5.5-10.5, 15.5-21.1 and
# 25.8-30.4 and rest (CLOSE) between: open = reach, rest = close on the object
GRASP_1 = (5.5, 10.5)  # pick: the object goes in once the hand is open wide enough
BUTTON = (12.0, 13.0)  # button pressed while EMG says CLOSE and the hand holds the object
PLACE = (15.5, 21.0)  # the hand opens: the object is put down
MYO_LOST = 18.0  # armband link lost with the hand held open
CUTS = ((22.5, 1.0), (32.0, 1.5))  # power cut at, off for (s)
GRASP_2 = (25.8, 30.4)  # pick again, after the first reboot
END = 36.0


@dataclass
class Day:
    res: RunResult
    rig: Rig
    flash: Path
    stroke: float
    grasps: list[float] = field(default_factory=list)
    places: list[float] = field(default_factory=list)
    probes: list[tuple[float, bool, float]] = field(default_factory=list)  # t, holding, hand
    scans_at_cut: int = -1

    def holding(self, t0: float, t1: float) -> list[bool]:
        return [h for t, h, _ in self.probes if t0 <= t < t1]


@pytest.fixture(scope="module")
def day(tmp_path_factory, image, package, split) -> Day:
    flash = _flash(tmp_path_factory.mktemp("standalone") / "flash", image, package,
                   PlantParams(), mode="emg", calibrate_at_boot=True)
    rec = split.test
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    rig = Rig(flash, Plant(PlantParams(), seed=4), replay)
    rig.effort = demo._effort_from(rec, replay)
    d = Day(res=None, rig=rig, flash=flash, stroke=0.0)  # type: ignore[arg-type]

    def grasp(r: Rig) -> None:
        if r.plant.object_mm is None and r.plant.hand_mm > WIDTH_MM + 1.0:
            assert r.plant.grasp_object(WIDTH_MM)
            d.grasps.append(r.plant.t_us / 1e6)

    def place(r: Rig) -> None:
        if r.plant.object_mm is not None and r.plant.hand_mm > WIDTH_MM + 1.0:
            r.plant.release_object()
            d.places.append(r.plant.t_us / 1e6)

    def probe(r: Rig) -> None:
        d.probes.append((r.plant.t_us / 1e6, r.plant.holding, r.plant.hand_mm))

    for t in np.arange(0.0, END, 0.05):
        if GRASP_1[0] <= t < GRASP_1[1] or GRASP_2[0] <= t < GRASP_2[1]:
            rig.at(t, grasp)
        if PLACE[0] <= t < PLACE[1]:
            rig.at(t, place)
        rig.at(t + 0.025, probe)
    rig.at(BUTTON[0], lambda r: setattr(r.plant, "button", True))
    rig.at(BUTTON[1], lambda r: setattr(r.plant, "button", False))
    rig.at(MYO_LOST, lambda r: r.myo.disconnect(r.plant.t_us))
    rig.at(CUTS[0][0] - 0.001, lambda r: setattr(d, "scans_at_cut", r.myo.scans))
    for at, off in CUTS:
        rig.power_cut(at, off)
    d.res = rig.run(END)
    d.stroke = stroke_of(d.res)
    return d


def test_boots_alone_calibrates_then_emg_picks_and_places(day):
    res, stroke = day.res, day.stroke
    assert len(res.boots) == 3
    first = res.boot_console(0)
    assert any("MODEL loaded test" in ln for ln in first)
    assert any("MYO streaming EMG" in ln for ln in first)
    # calibration before EMG drove anything: nothing armed until it was done
    cal_t = boot_log(res, 0, "CALIBRATE")[-1][0]
    armed = [t for t, _ in boot_log(res, 0, "ARMED")]
    assert armed and armed[0] > cal_t
    assert 8.0 <= stroke <= 14.0  # this hand's stroke, not the 20 mm the flash came with
    assert json.loads((day.flash / "config.json").read_text())["stroke_mm"] == stroke
    t, duty = decided(res)
    assert duty[t < cal_t].max() == config.DEFAULTS["calib_duty"]
    # pick: EMG opened the hand to the calibrated stroke, the object went in ...
    tel = res.telemetry
    assert len(day.grasps) == 2 and GRASP_1[0] < day.grasps[0] < GRASP_1[1]
    k = np.searchsorted(tel["t_us"], day.grasps[0] * 1e6)
    assert tel["command"][k - 1] == 1  # OPEN
    tr = res.trace
    during = (tr["t_us"] > GRASP_1[0] * 1e6) & (tr["t_us"] < GRASP_1[1] * 1e6)
    assert stroke - 0.5 < tr["x_mm"][during].max() < stroke + 1.0
    # ... and EMG closed it on the object: held through the close phase
    assert all(day.holding(GRASP_1[1] + 1.0, BUTTON[0]))
    assert all(day.holding(BUTTON[1] + 1.0, PLACE[0]))
    close = (tel["t_us"] > GRASP_1[1] * 1e6 + 0.5e6) & (tel["t_us"] < BUTTON[0] * 1e6)
    assert (tel["command"][close] == 0).all()
    # place: the hand opened again and let go of it
    assert len(day.places) == 1 and PLACE[0] < day.places[0] < MYO_LOST
    # pick again after the first reboot, held through the second power cut and after it
    assert GRASP_2[0] < day.grasps[1] < GRASP_2[1]
    assert res.boots[1].t0_us < day.grasps[1] * 1e6 < res.boots[2].t0_us
    assert all(day.holding(GRASP_2[1] + 1.0, END)) and day.holding(CUTS[1][0], END)


def test_myo_lost_mid_grasp_releases_and_resumes_only_on_close(day):
    res = day.res
    cut = MYO_LOST * 1e6
    t, duty = decided(res)
    assert x_at(res, cut) > 0.8 * day.stroke and duty[t < cut][-1] >= 0  # held open
    extend = t[(t >= cut) & (duty < 0)][0]
    assert extend - cut <= PERIOD_US  # the loss is seen at once; 100 ms at the latest
    tr = res.trace
    later = (tr["t_us"] > cut + 1.0e6) & (tr["t_us"] < cut + 2.0e6)
    assert tr["x_mm"][later].max() < 0.5 and tr["hand_mm"][later].max() < 0.5  # not held open
    back = [t_ for t_, ln in boot_log(res, 0, "MYO") if "streaming EMG" in ln and t_ > cut]
    clear = [t_ for t_, _ in boot_log(res, 0, "CLEAR", "EMG_TIMEOUT") if t_ > cut]
    armed = [t_ for t_, _ in boot_log(res, 0, "ARMED") if t_ > cut]
    assert back and clear and armed and back[0] < clear[0] <= armed[0]
    tel = res.telemetry
    between = (tel["t_us"] > clear[0]) & (tel["t_us"] < armed[0])
    assert (tel["command"][between] == 1).any()  # EMG said OPEN after it came back ...
    assert duty[(t > cut) & (t < armed[0])].max() <= 0  # ... and was not followed
    k = np.searchsorted(tel["t_us"], armed[0], side="right")  # the frames that step had
    assert tel["command"][k - 1] == 0  # resumed on CLOSE


def test_button_overrides_emg_while_held_and_releases_at_once(day):
    res = day.res
    on, off = BUTTON[0] * 1e6, BUTTON[1] * 1e6
    tel = res.telemetry
    held = (tel["t_us"] > on) & (tel["t_us"] < off)
    assert (tel["command"][held] == 0).all()  # EMG said CLOSE the whole time
    t, duty = decided(res)
    assert duty[(t > on + 2 * PERIOD_US) & (t < on + 0.3e6)].min() > 0  # retracting anyway
    assert x_at(res, off) > 0.9 * day.stroke
    release = t[(t >= off) & (duty < 0)][0]
    assert release - off <= 2 * PERIOD_US  # two equal reads debounce the button
    assert duty[(t > release) & (t < off + 1.0e6)].max() <= 0
    assert not any(day.holding(off - 0.3, off))  # the hand was open ...
    assert all(day.holding(off + 1.0, PLACE[0]))  # ... and closed on the object again


def test_power_cut_comes_back_to_the_same_state(day):
    res, rig = day.res, day.rig
    for i, (at, off) in enumerate(CUTS):
        assert res.boots[i].returncode == -9  # killed, no clean shutdown
        assert not [ln for ln in res.boot_console(i) if " STOP " in ln]
        assert res.boots[i + 1].t0_us == round((at + off) * 1e6)
        t, duty = decided(res)
        assert duty[(t >= at * 1e6) & (t < (at + off) * 1e6)].max() == 0  # unpowered
    assert res.returncode == 0  # the last boot ran until the rig switched it off
    addr = ADDRESS.hex()
    assert json.loads((day.flash / "config.json").read_text())["myo_address"] == addr
    assert sum("remembered" in ln for ln in res.console) == 1  # saved once
    assert day.scans_at_cut >= 1 and rig.myo.scans == day.scans_at_cut  # no scan after
    model = [ln.split(" ", 1)[1] for ln in res.console if " MODEL " in ln]
    assert len(model) == 3 and len(set(model)) == 1  # the same package, every boot
    for boot in (1, 2):
        lines = res.boot_console(boot)
        assert not [ln for ln in lines if " CALIBRATE " in ln]  # not asked again
        assert [ln for ln in lines if f"BOOT mode=0 emg_mode=3 stroke={day.stroke}" in ln]
        assert [ln for ln in lines if "MYO streaming EMG" in ln]
        assert [ln for ln in lines if " ARMED " in ln]
    # after the first reboot EMG opens the hand to the calibrated stroke, not further
    tr = res.trace
    during = (tr["t_us"] > GRASP_2[0] * 1e6) & (tr["t_us"] < GRASP_2[1] * 1e6)
    assert day.stroke - 0.5 < tr["x_mm"][during].max() < day.stroke + 1.0
    # telemetry flows in every boot, on the plant's clock
    tel_t = res.telemetry["t_us"]
    assert np.all(np.diff(tel_t) > 0)
    for b in res.boots[1:]:
        assert ((tel_t > b.t0_us) & (tel_t < b.t0_us + 3e6)).sum() > 50


def test_event_log_on_flash_survives_every_power_cut(day):
    res = day.res
    on_flash = (day.flash / "events.log").read_text().splitlines()
    consoles = [res.boot_console(i) for i in range(len(res.boots))]
    assert all(consoles)
    assert on_flash == [ln for c in consoles for ln in c]  # every line, in order
    assert on_flash[len(consoles[0])].split()[2:4] == ["MODEL", "loaded"]  # boot 2 follows


def test_power_cut_with_the_tendon_retracted_lets_the_hand_close_without_power(tmp_path, image):
    """The rig's power cut itself: the firmware dies mid-hold, the plant does not reset.
    The non-backdrivable gearbox would hold the hand open at this tension for the whole
    outage; the power-to-engage clutch opens with the power instead, and the hand's own
    tone pays the tendon out (README, "What the hardware needs")."""
    flash = _flash(tmp_path / "flash", image, None, PlantParams(), mode="button")
    rig = Rig(flash, Plant(PlantParams(), seed=5))
    rig.at(1.0, lambda r: setattr(r.plant, "button", True))
    rig.power_cut(1.6, 2.0)  # half way open: ~10 mm, ~26 N
    res = rig.run(5.0)
    tr = res.trace
    off = (tr["t_us"] >= 1.6e6) & (tr["t_us"] <= 3.6e6)
    x_cut = x_at(res, 1.6e6)
    assert x_cut > 5.0
    assert (tr["duty"][off][1:] == 0).all() and (tr["clutch"][off][1:] == 0).all()
    later = off & (tr["t_us"] >= 2.6e6)
    assert tr["x_mm"][later].max() < 0.5 and tr["hand_mm"][later].max() < 0.5  # free
    assert tr["tension_n"][later].max() < PlantParams().spool_drag_n + 0.5
    assert [b.returncode for b in res.boots] == [-9, 0]
    assert [ln for ln in res.boot_console(1) if ln.startswith("2:0.000 I BOOT ")]  # clock from 0
    assert res.boots[1].t0_us == 3_600_000


def test_power_cut_with_the_hand_held_open_lets_it_close_after_reboot(tmp_path, image):
    """Boot homing: the tendon is driven out to the extended end stop before the encoder is
    zeroed and the load cell tared, so the hand closes and later forces read true."""
    flash = _flash(tmp_path / "flash", image, None, PlantParams(), mode="button")
    rig = Rig(flash, Plant(PlantParams(), seed=5))
    rig.at(1.0, lambda r: setattr(r.plant, "button", True))
    rig.at(2.2, lambda r: setattr(r.plant, "button", False))  # let go while it is off
    rig.power_cut(2.0, 0.5)  # tendon ~10 mm out, ~27 N: the idle gearbox holds it
    res = rig.run(5.0)
    assert x_at(res, 2.0e6) > 8.0
    tr = res.trace
    assert tr["hand_mm"][tr["t_us"] > 4.0e6].max() < 0.5  # the safe state: hand closed
    assert any(" HOME extended end stop found" in ln for ln in res.boot_console(1))

