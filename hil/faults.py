"""The single-fault matrix (docs/safety.md): every single fault injected in the emulator,
one at a time, with the hand held open when it strikes; the table of what the device
did, judged on the plant.

    python -m hil.faults [--out build/faults] [--quick] [--cost 62]

For each fault: the fault code the device raised and when, the reaction, the time from
the injection to the hand being free (the tendon slack, below `slack_n`, for good) in
control periods, and the tendon's position and force at the end. A fault fails the
matrix (and the command exits 1) when it leaves the hand held open, lets the tendon
force stay above the hard limit past the reaction bound, or lets the motor retract on
bad input; or when the device does not raise the fault it should.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.export import export_forest
from hil import demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import F_CONSOLE_MEM, F_ENCODER_IO, F_HANG, Rig, RunResult
from host import eventlog, train
from host.firmware import use_firmware
from host.flash import build_image, install_emulated

use_firmware()
from core import config  # noqa: E402
from core import faults as codes  # noqa: E402

PERIOD_US = 1_000_000 // config.DEFAULTS["control_hz"]
SLACK_N = config.DEFAULTS["slack_n"]
HARD_N = config.DEFAULTS["force_hard_n"]
STROKE = 20.0
PRESS_S = 1.5  # the user presses once the device is ready: with the cost model on it is
# armed ~1.1 s after power-on (tared at 0.55 s, LOADCELL_SILENT cleared 0.5 s later), and a
# press held from before that must be let go first (core.app)
HOLD_S = 3.0  # the hand is held open from PRESS_S (button) or by EMG when the fault strikes


@dataclass
class Fault:
    name: str
    hazard: str  # what it would do unchecked
    inject: Callable[[Rig], None]  # at `at_s`
    expect: str  # the fault code the device must raise ("" when none)
    mode: str = "button"
    at_s: float = HOLD_S
    run_s: float = 7.0
    bad_input: bool = False  # nothing may retract after the injection
    cfg: dict = field(default_factory=dict)
    flash: Callable[[Path], None] | None = None  # damage the flash before boot
    plant: dict = field(default_factory=dict)
    hold: bool = True  # the user holds the button (button mode) from 1 s to `release_s`
    release_s: float | None = None
    boot: bool = False  # the fault is there from power-on: judged from the boot
    long: bool = False  # minutes of device time: `make faults` only
    check: Callable[[RunResult, Rig], str] | None = None  # further judgement: "" or why
    setup: Callable[[Rig], None] | None = None  # before the run (e.g. a host connects)


@dataclass
class Row:
    name: str
    hazard: str
    expect: str
    raised: str  # the fault codes logged after the injection
    detect_periods: float | None  # injection -> the expected fault raised
    free_periods: float | None  # injection -> the tendon slack for good
    x_mm: float
    hand_mm: float
    force_n: float
    peak_after_n: float
    ok: bool
    why: str


def _press(r: Rig) -> None:
    r.plant.button = True


def _release(r: Rig) -> None:
    r.plant.button = False


def _config_file(text: str) -> Callable[[Path], None]:
    def damage(flash: Path) -> None:
        (flash / "config.json").write_text(text)
    return damage


def _config_merge(**changes: object) -> Callable[[Path], None]:
    def damage(flash: Path) -> None:
        cfg = json.loads((flash / "config.json").read_text())
        cfg.update(changes)
        (flash / "config.json").write_text(json.dumps(cfg))
    return damage


def _no_config(flash: Path) -> None:
    (flash / "config.json").unlink()


def _usb_deaf(r: Rig) -> None:
    assert r.serial is not None
    r.serial.stop_reading()


def _usb_check(res: RunResult, rig: Rig) -> str:
    return "" if res.overruns == 0 else f"{res.overruns} overruns while the host did not read"


def _ble_host(rig: Rig) -> None:
    """A bonded host on the BLE link from 0.5 s: the device notifies it every frame."""
    rig.at(0.5, lambda r: r.host_radio.connect())
    rig.at(0.7, lambda r: r.host_radio.pair(bond=True))


def _ble_starved(r: Rig) -> None:
    r.notify_credit = 1  # NimBLE's buffers all but gone: nearly every notify fails


def _ble_check(res: RunResult, rig: Rig) -> str:
    if not any("encrypted and bonded" in ln for ln in res.console):
        return "no bonded host: nothing was notified"
    if any(" EXCEPTION " in ln for ln in res.console):
        return "a failed notify raised in the control step"
    return ""


def _stops_feeding_at(t_s: float) -> Callable[[Rig], None]:
    """A firmware bug in the image: the loop keeps running but stops feeding the watchdog
    `t_s` after each power-on (the emulated board drops the feeds: code on the flash never
    runs, so the bug cannot be planted there)."""
    def setup(rig: Rig) -> None:
        rig.wdt_stops_s = t_s
    return setup


def _watchdog_check(res: RunResult, rig: Rig) -> str:
    """After the reset the board boots again and comes up safe: it knows why it reset,
    homes (extending), and nothing retracts (the user let go during the reset)."""
    if not res.resets or len(res.boots) < 2 or res.boots[1].cause != "watchdog":
        return "no reboot after a watchdog reset"
    again = res.boot_console(1)
    if not any("watchdog reset" in ln for ln in again):
        return "the reboot did not log the watchdog reset"
    if not any(" HOME " in ln for ln in again):
        return "the reboot did not home"
    tr = res.trace
    if (tr["duty"][tr["t_us"] > res.resets[0][0]] > 0).any():
        return "retracted after the reset"
    return ""


def _lease_check(res: RunResult, rig: Rig) -> str:
    lapsed = [r for r in eventlog.records(_flash_log(res))
              if r.code == "HOST" and "lease" in r.text]
    return "" if lapsed else "no lease expiry logged"


def faults() -> list[Fault]:
    hold = "hand held open"
    return [
        Fault("load cell silent (DOUT stuck high)", "pull without force sensing",
              lambda r: r.plant.loadcell_fault("silent"), "LOADCELL_SILENT"),
        Fault("load cell silent for 20 min (tick wrap)", "fault expires by itself at 537 s",
              _silent_then_press, "LOADCELL_SILENT", run_s=1230.0, release_s=5.0, long=True,
              check=lambda res, rig: "" if _never_retracts_after(res, 700.0) else
              "retracted on a later press with the cell still silent"),
        Fault("load cell saturated", "pull without force sensing",
              lambda r: r.plant.loadcell_fault("saturated"), "LOADCELL_RANGE"),
        Fault("load cell frozen at a plausible value", "force limits blind",
              lambda r: r.plant.loadcell_fault("frozen"), "LOADCELL_STUCK"),
        Fault("load cell frozen from power-on (tares to it)", "force limits blind",
              lambda r: r.plant.loadcell_fault("frozen"), "LOADCELL_STUCK", at_s=0.0,
              boot=True, bad_input=True),
        Fault("load cell data line stuck low (reads 0)", "force limits blind",
              lambda r: r.plant.loadcell_fault("low"), "LOADCELL_STUCK"),
        Fault("force spike 90 N (spasm)", "excess force on the fingers",
              lambda r: r.plant.force_spike(90.0, 300_000), "FORCE_HARD"),
        Fault("motor jammed", hold, lambda r: r.plant.motor_stall(True), "STALL"),
        Fault("encoder stuck, then pressed", "release believes it is home",
              lambda r: r.plant.encoder_stuck(True), "ENCODER", at_s=0.5),
        Fault("encoder reversed from power-on", "drives to the end stop",
              lambda r: r.plant.encoder_reversed(True), "ENCODER", at_s=0.0, boot=True),
        Fault("H-bridge switch stuck on (retracting)", "motor pulls whatever the command",
              lambda r: r.plant.bridge_stuck(600), "ENCODER", hold=False, at_s=1.5),
        Fault("encoder read error (exception in the loop)", hold,
              lambda r: r.inject(F_ENCODER_IO), "EXCEPTION"),
        Fault("exception in the loop and in the fault path", "loop dies, tendon stays",
              lambda r: r.inject(F_ENCODER_IO | F_CONSOLE_MEM), "EXCEPTION"),
        Fault("firmware hangs (watchdog)", "PWM stays at its last duty",
              lambda r: r.inject(F_HANG), "WATCHDOG"),
        Fault("firmware stops feeding the watchdog", "loop runs on unwatched",
              lambda r: None, "WATCHDOG", setup=_stops_feeding_at(HOLD_S), release_s=3.8,
              check=_watchdog_check),
        Fault("power cut", "gearbox holds the hand open unpowered",
              lambda r: r.power_cut(r.plant.t_us / 1e6, 3.0), ""),
        Fault("button stuck", hold, lambda r: None, "BUTTON_STUCK", at_s=1.0,
              cfg={"button_max_ms": 4000}, run_s=10.0),
        Fault("config: hard limit 500 N", "no force limit", lambda r: None, "CONFIG",
              at_s=0.0, boot=True, bad_input=True, flash=_config_merge(force_hard_n=500.0)),
        Fault("config: control_hz 0", "crash at every boot", lambda r: None, "CONFIG",
              at_s=0.0, boot=True, bad_input=True, flash=_config_merge(control_hz=0)),
        Fault("config: unreadable file", "nominal load cell scale", lambda r: None, "CONFIG",
              at_s=0.0, boot=True, bad_input=True, flash=_config_file('{"stroke_mm": 2')),
        Fault("config: missing", "uncalibrated device actuates", lambda r: None, "CONFIG",
              at_s=0.0, boot=True, bad_input=True, flash=_no_config),
        Fault("USB host stops reading", "loop blocks in a USB write", _usb_deaf, "",
              release_s=5.0, check=_usb_check),
        Fault("BLE stack out of buffers (bonded host)", "notify raises in the step",
              _ble_starved, "", release_s=5.0, setup=_ble_host, check=_ble_check),
        Fault("host goes silent in host mode (lease)", hold, lambda r: None, "",
              mode="host", hold=False, run_s=25.0, check=_lease_check),
        Fault("Myo link lost", hold, lambda r: r.myo.disconnect(r.plant.t_us),
              "EMG_TIMEOUT", mode="emg"),
        Fault("Myo silent (notifications lost)", hold,
              lambda r: setattr(r.myo, "drop_p", 1.0), "EMG_TIMEOUT", mode="emg"),
        Fault("Myo corrupt packets", "garbage classified",
              lambda r: setattr(r.myo, "corrupt_p", 1.0), "EMG_TIMEOUT", mode="emg",
              bad_input=True),
        Fault("Myo link stall 3 s (supervision timeout)", hold,
              lambda r: r.myo.stall(r.plant.t_us, 3.0), "EMG_TIMEOUT", mode="emg"),
        Fault("EMG too fast (100 frames/s)", "median window and features mistimed",
              lambda r: r.myo.source.rescale(2.0), "EMG_RATE", mode="emg"),
        Fault("EMG too slow (25 frames/s)", "median window and features mistimed",
              lambda r: r.myo.source.rescale(0.5), "EMG_RATE", mode="emg"),
    ]


def _silent_then_press(r: Rig) -> None:
    """The cell goes silent for good; 15 and 18 min later the user presses the button (the
    old tick-difference age read the silence as fresh again after 537 s)."""
    r.plant.loadcell_fault("silent")
    for on in (900.0, 1080.0):
        r.at(on, _press)
        r.at(on + 20.0, _release)


def _never_retracts_after(res: RunResult, t_s: float) -> bool:
    tr = res.trace
    return bool((tr["duty"][tr["t_us"] > t_s * 1e6] <= 0).all())


class Bench:
    """The shared parts: the firmware image and a model package trained once."""

    def __init__(self, out: Path, cost: float = 0.0):
        self.out = out
        self.cost = cost
        out.mkdir(parents=True, exist_ok=True)
        self.image = build_image("emu", out / "image")
        self.split = demo.split_session(demo.DATA / "12345-1")
        model = train.train_forest(self.split.train, n_estimators=10, max_depth=8, seed=0)
        self.package = export_forest(model, out / "package", model_id="faults",
                                     extra_manifest=demo.manifest_extra()).dir

    def rig(self, f: Fault, k: int) -> Rig:
        conf = demo.device_config(PlantParams(), stroke_mm=STROKE)
        conf.update(mode=f.mode, **f.cfg)
        if f.mode == "host":
            conf["host_lease_ms"] = 1000
        flash = install_emulated(self.image, self.out / f"flash-{k}", self.package, conf)
        for name in ("events.log", "events.old.log", "boots"):
            (flash / name).unlink(missing_ok=True)
        if f.flash is not None:
            f.flash(flash)
        rec = self.split.test
        replay = None
        if f.mode in ("emg", "host") or f.setup is _ble_host:  # the stream makes telemetry
            emg = np.tile(rec.emg, (int(f.run_s // rec.duration_s) + 2, 1))
            replay = Replay(emg, rec.rate_hz, rec.emg_mode)
        rig = Rig(flash, Plant(PlantParams(**f.plant), seed=10 + k), replay,
                  cost_factor=self.cost)
        if replay is not None:
            rig.effort = demo._effort_from(rec, replay)
        return rig


def at_open(bench: Bench) -> float:
    """A moment the replayed stream holds the hand open (as tests/test_hil.py)."""
    rec = bench.split.test
    opens = np.flatnonzero(np.diff((rec.intent == 1).astype(int)) == 1)
    return demo.BOOT_TO_STREAM_S + (opens[1] + 1) / rec.rate_hz + 3.0


def run_one(bench: Bench, f: Fault, k: int) -> Row:
    rig = bench.rig(f, k)
    if f.mode == "host":
        return _host_silent(f, rig)
    if f.setup is not None:
        f.setup(rig)
    at = f.at_s
    if f.mode == "emg":
        at = at_open(bench)
    elif f.mode == "button" and f.hold:
        rig.at(PRESS_S, _press)
        rig.at(f.release_s if f.release_s is not None else f.run_s - 2.5, _release)
    if f.boot:
        f.inject(rig) if at == 0.0 else rig.at(at, f.inject)
    else:
        rig.at(at, f.inject)
    run_s = max(f.run_s, at + 4.5)
    res = rig.run(run_s)
    return judge(f, res, rig, at)


def _host_silent(f: Fault, rig: Rig) -> Row:
    """A real host (host.devlink over the rig's pty) provisions the device, puts it in
    host mode, holds the tendon at 90 % under a lease, and goes silent (it crashed, the
    cable came out): the device must let go by itself within host_lease_ms."""
    import threading
    import time

    from hil.serial_port import SerialPort
    from host.devlink import DeviceLink, SerialTransport

    rig.serial = SerialPort(pty=True)
    rig.max_speed = 4.0  # the host runs on wall time
    out: list[RunResult] = []
    runner = threading.Thread(target=lambda: out.append(rig.run(f.run_s)), daemon=True)
    runner.start()
    key = (rig.flash / "secret.bin").read_bytes()  # provisioned once, in maintenance mode
    at = f.run_s
    with DeviceLink(SerialTransport(rig.serial.path), key=key, timeout=10.0) as dev:
        dev.wait_ready()
        dev.set_mode("host")
        with dev.lease(every_s=0.02):
            dev.tendon(0.9)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not (
                    dev.telemetry and dev.telemetry[-1][7] > 1500):  # 15 mm: held open
                time.sleep(0.01)
            at = rig.plant.t_us / 1e6  # the host dies here, mid-hold
    runner.join(timeout=120)
    return judge(f, out[0], rig, at)


def judge(f: Fault, res: RunResult, rig: Rig, at: float) -> Row:
    tr = res.trace
    t = tr["t_us"]
    at_us = at * 1e6
    after = t >= at_us
    raised, detect = _raised(f, res, at_us)
    slack = tr["tension_n"] < SLACK_N
    free_at = None
    if slack[-1]:
        held = np.flatnonzero(~slack & after)
        last = t[held[-1]] if len(held) else at_us
        free_at = max(last - at_us, 0.0) / PERIOD_US
    why = []
    if f.expect and f.expect not in raised:
        why.append(f"{f.expect} not raised")
    if not slack[-1] and tr["hand_mm"][-1] > 1.0:
        why.append("hand held open at the end")
    bound_us = at_us + (detect or 0.0) * PERIOD_US + 50 * PERIOD_US
    late = t > bound_us
    if late.any() and tr["tension_n"][late].max() > HARD_N:
        why.append(f"force {tr['tension_n'][late].max():.0f} N above the hard limit late")
    if f.bad_input:  # from the moment the device could know: boot, or the detection
        start = 0.0 if f.boot else at_us + ((detect or 0.0) + 1) * PERIOD_US
        if (tr["duty"][t > start] > 0).any():
            why.append("the motor retracted on bad input")
    if f.check is not None:
        extra = f.check(res, rig)
        if extra:
            why.append(extra)
    return Row(f.name, f.hazard, f.expect or "-", ",".join(dict.fromkeys(raised)) or "-",
               detect, free_at, float(tr["x_mm"][-1]), float(tr["hand_mm"][-1]),
               float(tr["tension_n"][-1]),
               float(tr["tension_n"][after].max()) if after.any() else 0.0,
               not why, "; ".join(why))


def _flash_log(res: RunResult) -> list[str]:
    """The event log as the device wrote it to flash (the console may have failed)."""
    flash = res.flash
    lines: list[str] = []
    for name in ("events.old.log", "events.log"):
        p = flash / name
        if p.exists():
            lines += p.read_text(errors="replace").splitlines()
    return lines


def _raised(f: Fault, res: RunResult, at_us: float) -> tuple[list[str], float | None]:
    """The fault codes raised from the injection on, and when the expected one was: from
    the log lines and from the telemetry's fault word (a fault whose log line could not
    be written, a console that raises, still shows there)."""
    boot_t0 = {i + 1: b.t0_us for i, b in enumerate(res.boots)}
    seen: dict[str, float] = {}
    for r in eventlog.records(_flash_log(res)):
        t_abs = boot_t0.get(r.boot, 0) + r.t_ms * 1000
        if r.code == "FAULT" and (t_abs >= at_us - PERIOD_US or f.boot):
            seen.setdefault(r.word, t_abs)
    tel = res.telemetry
    for bit, label in codes.NAMES:
        if not bit & codes.SAFE_MASK:
            continue
        on = (tel["faults"].astype(int) & bit) != 0
        hit = np.flatnonzero(on & ((tel["t_us"] >= at_us - PERIOD_US) | f.boot))
        if len(hit):
            seen[label] = min(seen.get(label, np.inf), float(tel["t_us"][hit[0]]))
    if res.resets:
        seen.setdefault("WATCHDOG", float(res.resets[0][0]))
    when = seen.get(f.expect)
    detect = None if when is None else max(when - at_us, 0.0) / PERIOD_US
    return sorted(seen, key=seen.__getitem__), detect


def table(rows: list[Row]) -> str:
    def p(v: float | None) -> str:
        return "never" if v is None else f"{v:.0f}"
    out = ["| single fault | hazard unchecked | expected | raised | periods to detect | "
           "periods to hand free | tendon after | force after | peak after | verdict |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r.name} | {r.hazard} | {r.expect} | {r.raised} | "
                   f"{p(r.detect_periods)} | {p(r.free_periods)} | {r.x_mm:.1f} mm | "
                   f"{r.force_n:.1f} N | {r.peak_after_n:.0f} N | "
                   f"{'ok' if r.ok else 'FAIL: ' + r.why} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("build/faults"))
    ap.add_argument("--quick", action="store_true", help="skip the long (minutes) faults")
    ap.add_argument("--cost", type=float, default=float(os.getenv("COST", "0") or 0),
                    help="cost factor (hil/cost.py); 0: deterministic")
    ap.add_argument("--only", default="", help="run the faults whose name contains this")
    args = ap.parse_args(argv)
    bench = Bench(args.out, args.cost)
    rows = []
    for k, f in enumerate(faults()):
        if (args.quick and f.long) or args.only not in f.name:
            continue
        row = run_one(bench, f, k)
        rows.append(row)
        print(f"{'ok  ' if row.ok else 'FAIL'} {row.name}" + (f": {row.why}" if row.why else ""),
              flush=True)
    text = table(rows)
    (args.out / "report.md").write_text(
        f"# Single-fault matrix (cost factor {args.cost})\n\n{text}\n")
    print()
    print(text)
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
