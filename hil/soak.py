"""Soak: hours of emulated wear with the cost model on, and what a long run must keep.

    python -m hil.soak [--hours 4] [--cost 62] [--out build/soak] [--package shipped]

The firmware runs EMG control, with the package `orthosis train` would make from the
first halves of session 12345-1 (or the paper's), from the second halves replayed and
looped for `hours` of device time (the hand opening and closing as the recording says),
at the emulator's fastest rate, with every control step charged its cost on the ESP32-S3
(hil/cost.py). The
device writes a HEALTH record every 10 min (heap after collection, worst step,
overruns, lost log lines). The soak fails (exit 1) on heap growth, any fault, a lost
log record or a log whose flash copy differs from what was logged, more than 0.1 % of
periods whose work outlasted the period (collections aside), a collection longer than
three periods, or a watchdog reset.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import threading
import time
from pathlib import Path

from codegen.export import export_forest
from hil import cost, demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from host import eventlog, train
from host.datasets import OPEN
from host.flash import build_image, install_emulated

HEAP_GROWTH_MAX = 1024  # bytes of live heap the last HEALTH may hold over the first
GC_PERIODS_MAX = 3  # a collection may delay the next step by this many control periods
SLOW_SHARE_MAX = 0.001  # periods (collections aside) whose work may outlast the period
BOOT_FAULTS = ("LOADCELL_SILENT", "EMG_TIMEOUT")  # until tared and streaming
WARNINGS_FAIL = ("MODEL", "PACKAGE", "MYO", "BLE", "RING_OVERFLOW", "CONFIG")
FRAME_HZ = 50
FRAMES_MIN_SHARE = 0.99  # of the 50 Hz frames from the first stream on
STALLS_PER_STEP_MAX = 0.05  # stall-guard gaps allowed per control step: the host's holds
# come about one in 70 steps here; a firmware path past the guard would recur in every step,
# frame or load-cell conversion (0.5 a step or more)
BUSY_LOAD = 1.6  # a 1-minute load average above this: other work shared the machine


PACKAGES = ("shipped", "paper")


def run(hours: float, cost_factor: float, out: Path, seed: int = 0,
        package: str = "shipped", profile: str = "esp32s3") -> RunResult:
    """package: "shipped" trains as `orthosis train` does (features, forest and filter
    chosen by cross-validation: what a patient wears), "paper" the paper's envelope
    features with a fixed forest (the HIL fixtures')."""
    out.mkdir(parents=True, exist_ok=True)
    if package == "shipped":
        from host import evidence

        tr_s, te_s = evidence.within_split(demo.DATA / "12345-1")
        pkg = demo.train_package([tr_s], out / "package", profile, seed=seed)
        rec = demo.even(te_s).rec
    elif package == "paper":
        split = demo.split_session(demo.DATA / "12345-1")
        model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=seed)
        pkg = export_forest(model, out / "package", model_id="soak",
                            extra_manifest=demo.manifest_extra()).dir
        rec = split.test
    else:
        raise ValueError(f"package must be one of {PACKAGES}, got {package!r}")
    image = build_image("emu", out / "image")
    flash = install_emulated(image, out / "flash", pkg,
                             demo.device_config(PlantParams(), 20.0, rec.emg_mode))
    for name in ("events.log", "events.old.log", "boots"):
        (flash / name).unlink(missing_ok=True)
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode, loop=True)
    rig = Rig(flash, Plant(PlantParams(), seed=seed), replay, profile=profile,
              cost_factor=cost_factor, keep=False)
    n = len(rec)

    def effort(t_us: int) -> tuple[float, float]:
        if replay.t0_us is None or t_us < replay.t0_us:
            return 0.0, 0.0
        i = int((t_us - replay.t0_us) / 1e6 * rec.rate_hz) % n
        return (0.3, 0.0) if rec.intent[i] == OPEN else (0.0, 0.0)

    rig.effort = effort
    return rig.run(hours * 3600.0)


def judge(res: RunResult, hours: float | None = None) -> tuple[list[str], dict]:
    lines = res.console
    records = eventlog.records(lines)
    health = [_fields(r.text) | {"t_s": r.t_ms / 1000} for r in records if r.code == "HEALTH"]
    stop = [_fields(r.text) for r in records if r.code == "STOP"]
    # at boot the load cell is silent until tared and EMG absent until the Myo streams:
    # those two, raised before both, are expected; any other error or fault is not
    ready = [r.t_ms for r in records if r.code == "TARE" or r.code == "MYO"
             and "streaming" in r.text]
    up_ms = max(ready) if len(ready) >= 2 else float("inf")
    faults = [f"{r.t_ms / 1000:.0f} s {r.word}" for r in records if r.code == "FAULT"
              and not (r.word in BOOT_FAULTS and r.t_ms < up_ms)]
    errors = [f"{r.t_ms / 1000:.0f} s {r.level} {r.code}" for r in records
              if (r.level == "E" and r.code != "FAULT")
              or (r.level == "W" and r.code in WARNINGS_FAIL)]
    fails = []
    if up_ms == float("inf"):
        fails.append("the load cell was never tared or the Myo never streamed")
    if errors:
        fails.append("errors: " + ", ".join(errors[:5]))
    boots = [r for r in records if r.code == "BOOT"]
    if not boots or any(_fields(r.text).get("mode", -1) != 0 for r in boots) \
            or any(r.code == "MODE" for r in records):
        fails.append("not in EMG mode throughout")
    if len(health) < 2:
        fails.append(f"only {len(health)} HEALTH records")
    else:
        growth = health[-1]["heap_live"] - health[0]["heap_live"]
        if growth > HEAP_GROWTH_MAX:
            fails.append(f"live heap grew {growth} B")
    if faults:
        fails.append("faults: " + ", ".join(faults[:5]))
    final = stop[-1] if stop else {}
    if final.get("log_lost", 1):
        fails.append(f"{final.get('log_lost', '?')} log lines lost")
    on_flash = _flash_log(res)
    logged = [ln for ln in lines if eventlog.parse(ln) is not None]
    # the log keeps two files (core/log.py rotates): the flash holds the newest records,
    # each as logged, the older ones rotated out whole files at a time
    if not on_flash or on_flash != logged[len(logged) - len(on_flash):]:
        fails.append("the flash log differs from the console")
    period = 10_000
    if final.get("worst_gc_us", 0) > GC_PERIODS_MAX * period:
        fails.append(f"a collection took {final['worst_gc_us']} us")
    steps = max(final.get("steps", 1), 1)
    if final.get("slow", 0) > SLOW_SHARE_MAX * steps:
        fails.append(f"{final['slow']} of {steps} periods (collections aside) outlasted "
                     "by their work")
    if res.resets:
        fails.append(f"{len(res.resets)} watchdog resets")
    if hours is not None and res.sim_s < hours * 3600.0 - 1.0:
        fails.append(f"ran {res.sim_s:.0f} s of device time, not {hours * 3600:.0f}")
    if res.returncode not in (0, None):
        fails.append(f"the firmware exited {res.returncode}")
    # EMG frames at 50 Hz from the first stream to the end (a stalled armband, a mode that
    # is not EMG, a model dropped: control stops, the frames with it)
    want = FRAME_HZ * (res.sim_s - (up_ms / 1000 if up_ms != float("inf") else 0.0))
    if final.get("frames", 0) < FRAMES_MIN_SHARE * want:
        fails.append(f"{final.get('frames', 0)} EMG frames, {want:.0f} expected")
    stalls = _stalls(lines)
    if stalls[0] > STALLS_PER_STEP_MAX * steps:
        fails.append(f"{stalls[0]} host stalls left out of the clock ({stalls[1]} ms) in "
                     f"{steps} steps: more than {STALLS_PER_STEP_MAX} a step, a firmware "
                     "path, not the host")
    figures = {
        "device_h": round(res.sim_s / 3600, 2), "wall_s": round(res.wall_s, 1),
        "speed_x": round(res.speed, 1), "health": health, "stop": final,
        "rig_worst_step_us": res.worst_step_us, "returncode": res.returncode,
        "work_ms": {q: res.work_percentile(q) for q in (50, 90, 99, 99.9)},
        "stalls": stalls, "gaps": _gaps(lines),
    }
    return fails, figures


def _stalls(lines: list[str]) -> tuple[int, int]:
    """(gaps, ms) the emulator's stall guard left out, summed over the boots."""
    n = ms = 0
    for ln in lines:
        m = re.match(r"EMU host stalls left out: (\d+), (\d+) ms", ln)
        if m:
            n += int(m.group(1))
            ms += int(m.group(2))
    return n, ms


class _LoadWatch:
    """The host's 1-minute load average every few seconds, beside the run."""

    def __init__(self, every_s: float = 5.0):
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(every_s,), daemon=True)
        self._thread.start()

    def _watch(self, every_s: float) -> None:
        while not self._stop.wait(every_s):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.samples.append(os.getloadavg()[0])

    @property
    def mean(self) -> float:
        return sum(self.samples) / len(self.samples)

    @property
    def max(self) -> float:
        return max(self.samples)


def _gaps(lines: list[str]) -> list[int]:
    """The guard's histogram of gaps between looks at the clock, summed over the boots."""
    total: list[int] = []
    for ln in lines:
        if ln.startswith("EMU gaps"):
            counts = [int(x) for x in ln.rsplit(":", 1)[1].split()]
            total = [a + b for a, b in zip(total or [0] * len(counts), counts, strict=True)]
    return total


def _fields(text: str) -> dict:
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", text)}


def _flash_log(res: RunResult) -> list[str]:
    lines: list[str] = []
    for name in ("events.old.log", "events.log"):
        p = res.flash / name
        if p.exists():
            lines += p.read_text(errors="replace").splitlines()
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=4.0, help="device time (default 4 h)")
    ap.add_argument("--cost", type=float, default=cost.FACTOR_32,
                    help=f"cost factor (default {cost.FACTOR_32}, hil/cost.py)")
    ap.add_argument("--out", type=Path, default=Path("build/soak"))
    ap.add_argument("--package", choices=PACKAGES, default="shipped",
                    help="shipped: trained as `orthosis train` does (default); paper: the "
                         "paper's envelope features, 10 trees of depth 8")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    load = _LoadWatch()
    try:
        res = run(args.hours, args.cost, args.out, package=args.package)
    finally:
        load.stop()
    fails, fig = judge(res, args.hours)
    (args.out / "console.log").write_text("\n".join(res.console) + "\n")  # the whole log
    h = fig["health"]
    print(f"soak: {fig['device_h']} h of device time in {fig['wall_s']} s "
          f"({fig['speed_x']}x), cost factor {args.cost}, {args.package} package")
    if h:
        print(f"live heap after collection: first {h[0]['heap_live']} B, last "
              f"{h[-1]['heap_live']} B, max {max(x['heap_live'] for x in h)} B; "
              f"before-collection peak {fig['stop'].get('heap_hw')} B")
    st = fig["stop"]
    print(f"worst period's work (firmware clock): {st.get('worst_us')} us; with a collection "
          f"{st.get('worst_gc_us')} us; periods outlasted {st.get('slow')}, starts missed "
          f"{st.get('overruns')}; frames {st.get('frames')}; log lines lost "
          f"{st.get('log_lost')}")
    pct = ", ".join(f"p{q} {v}" for q, v in fig["work_ms"].items())
    print(f"work per period (ms, on the ESP32-S3 by the cost model): {pct}, "
          f"max {fig['rig_worst_step_us'] / 1000:.1f}")
    print(f"host stalls the cost model left out (emutime's guard, gaps over 64 us between "
          f"looks at the clock): {fig['stalls'][0]}, {fig['stalls'][1]} ms of host CPU")
    if fig["gaps"]:
        edges = [f"<{4 << i}" for i in range(len(fig["gaps"]) - 1)] + ["more"]
        print("  gaps (host us): " + ", ".join(f"{e} {n}" for e, n in
                                               zip(edges, fig["gaps"], strict=True)))
    for x in h:
        print(f"  {x['t_s'] / 3600:5.2f} h  heap_live {x['heap_live']:6d} B  worst "
              f"{x['worst_us']:6d} us  gc {x['worst_gc_us']:6d} us  slow {x['slow']}  "
              f"missed {x['overruns']}")
    print(f"host load average during the soak (the soak itself ~1): mean {load.mean:.2f}, "
          f"max {load.max:.2f}")
    if load.max > BUSY_LOAD:
        print("  the machine was busy: the cost model charges what the host's interrupts and "
              "contention add to the interpreter's CPU time, so the timing figures above "
              "overstate the device's; run make soak on an idle machine")
    print(f"({time.monotonic() - t0:.0f} s in all)")
    if fails:
        print("SOAK FAILED: " + "; ".join(fails))
        return 1
    print("soak ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
