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
periods whose work outlasted the period (a collection's own time aside), more than 0.1 %
of collecting periods longer than three periods (work and collection), either part over
200 ms, too many host stalls left out of the clock, or a watchdog reset. Shares, not only
the worst: the host's rare holds (hil/cost.py) land on a collection as on any step, while
a firmware that outlasts its period, or collects too long, does so again and again; the
200 ms cap is for the rare long path that is no host's.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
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

HEAP_GROWTH_MAX = 1024  # bytes of live heap any HEALTH record may hold over the first
GC_PERIODS_MAX = 3  # a collecting period may last this many control periods (the firmware
# counts those that take longer in all, work and collection: core/app.py GC_LONG_PERIODS) ...
GC_LONG_SHARE_MAX = 0.001  # ... in all but this share of its collections
SLOW_SHARE_MAX = 0.001  # periods whose work (collection aside) may outlast the period
WORST_MAX_US = 200_000  # and none, work or collection, longer than this (20 periods): the
# host's holds made at most 65 ms of either in 4 h on an idle machine here, 110 ms in 24 h
# beside other work; a firmware's rare long path (one collection in a thousand of 382 ms:
# REVIEW helper-25) is no host hold
BOOT_FAULTS = ("LOADCELL_SILENT", "EMG_TIMEOUT")  # until tared and streaming
WARNINGS_FAIL = ("MODEL", "PACKAGE", "MYO", "BLE", "RING_OVERFLOW", "CONFIG")
FRAME_HZ = 50
FRAMES_MIN_SHARE = 0.99  # of the 50 Hz frames from the first stream on
STALLS_PER_STEP_MAX = 0.1  # stall-guard gaps allowed per control step: the host's holds
# come about one in 30 steps here; a firmware path past the guard would recur in every step,
# frame or load-cell conversion (0.5 a step or more) ...
LEFT_OUT_US_PER_STEP_MAX = 4.0  # ... and host CPU they left out, per step: the host's is
# 1.8 to 2.4 us here; a 37 us native call every 20th step (2 ms on the device) made 3.1 to 4.7
# (REVIEW helper-25), one of 305 us 16.6
BUSY_CPUS = 0.25  # other work beside the soak, in CPUs kept busy: the machine was shared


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
        # the largest, not the last: a heap that grows and shrinks back is no flat heap
        growth = max(x["heap_live"] for x in health) - health[0]["heap_live"]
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
    # a host hold lands on a collection as on any period (hil/cost.py), and one collection
    # in thousands is the host's; a firmware's long collection (a grown or churning heap)
    # would recur in every one
    if "gcs" not in final or "long_gcs" not in final:
        fails.append("the firmware did not count its collections (gcs=, long_gcs=)")
    gcs, long_gcs = max(final.get("gcs", 1), 1), final.get("long_gcs", 0)
    if long_gcs > GC_LONG_SHARE_MAX * gcs:
        fails.append(f"{long_gcs} of {gcs} collecting periods took longer than "
                     f"{GC_PERIODS_MAX} periods")
    steps = max(final.get("steps", 1), 1)
    if final.get("slow", 0) > SLOW_SHARE_MAX * steps:
        fails.append(f"{final['slow']} of {steps} periods outlasted by their work")
    for key, what in (("worst_us", "a period's work"), ("worst_gc_us", "a collection")):
        if final.get(key, 0) > WORST_MAX_US:
            fails.append(f"{what} took {final[key]} us (at most {WORST_MAX_US})")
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
    elif stalls[1] * 1000 > LEFT_OUT_US_PER_STEP_MAX * steps:
        fails.append(f"the stall guard left out {stalls[1]} ms of host CPU in {steps} steps: "
                     f"more than {LEFT_OUT_US_PER_STEP_MAX} us a step, a firmware path, "
                     "not the host")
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


class _OtherWork:
    """CPU time the machine spent on work other than the soak's, while it ran: all CPUs'
    busy time (/proc/stat) less the soak's own and its firmware's. A load average cannot
    tell: the rig and the firmware share one CPU (hil/rig.py) and keep it at about 1.5 on
    their own."""

    def __init__(self) -> None:
        self._busy0, self._own0, self._t0 = _busy_s(), _own_s(), time.monotonic()

    def stop(self) -> float:
        """Other work, in CPUs kept busy on average (once the firmware has been waited)."""
        other = (_busy_s() - self._busy0) - (_own_s() - self._own0)
        return max(other, 0.0) / max(time.monotonic() - self._t0, 1e-9)


def _busy_s() -> float:
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]  # idle, iowait
    return (sum(v[:8]) - idle) / os.sysconf("SC_CLK_TCK")  # up to steal, not guests


def _own_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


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
    other = _OtherWork()
    try:
        res = run(args.hours, args.cost, args.out, package=args.package)
    finally:
        busy = other.stop()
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
    print(f"worst period's work (firmware clock, its collection aside): {st.get('worst_us')} "
          f"us; worst collection {st.get('worst_gc_us')} us; periods outlasted "
          f"{st.get('slow')}, starts missed {st.get('overruns')}; frames {st.get('frames')}; "
          f"log lines lost {st.get('log_lost')}")
    pct = ", ".join(f"p{q} {v}" for q, v in fig["work_ms"].items())
    print(f"work per period (ms, on the ESP32-S3 by the cost model): {pct}, "
          f"max {fig['rig_worst_step_us'] / 1000:.1f}")
    print(f"host stalls the cost model left out (emutime's guard, gaps over 32 us between "
          f"looks at the clock): {fig['stalls'][0]}, {fig['stalls'][1]} ms of host CPU")
    if fig["gaps"]:
        edges = [f"<{4 << i}" for i in range(len(fig["gaps"]) - 1)] + ["more"]
        print("  gaps (host us): " + ", ".join(f"{e} {n}" for e, n in
                                               zip(edges, fig["gaps"], strict=True)))
    for x in h:
        print(f"  {x['t_s'] / 3600:5.2f} h  heap_live {x['heap_live']:6d} B  worst "
              f"{x['worst_us']:6d} us  gc {x['worst_gc_us']:6d} us  slow {x['slow']}  "
              f"missed {x['overruns']}")
    print(f"other work on the machine during the soak: {busy:.2f} CPUs on average")
    if busy > BUSY_CPUS:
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
