"""Per-operation figures of the firmware, in one run: pipeline and control step inside
MicroPython, peak heap and emulator speed from the HIL demo.

    python -m hil.bench --profile esp32s3 --build build/bench

Prints a table and writes BUILD/bench.json. Reports, never judges: no figure here is
checked against a wall-clock limit (they are the unix port on this host, not the MCU).
The heap figures are the firmware's own and are shown against the profile's budget.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from codegen.export import export_forest
from hil import demo
from hil.emg_source import Replay
from hil.rig import HEAPS, MICROPYTHON
from host import cli, train
from host import donning as dn
from host import evaluate as ev
from host import thresholds as th
from host.firmware import use_firmware

use_firmware()
from core import config, featspec, features, myo, profiles  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tests" / "mp" / "bench_pipeline.py"
FRAME_HZ = 50

# what bench_pipeline.py prints, every one positive on a healthy run
KEYS = (
    "heap", "mpy", "payloads", "frames",
    "frontend_us_per_payload", "intent_us_per_frame", "classify_us_per_frame",
    "filter_us_per_frame", "intent_alloc_b_per_frame", "donning_map_us_per_payload",
    "features",
    "button_steps", "button_step_us", "button_step_max_us", "button_gc_us",
    "emg_steps", "emg_step_us", "emg_step_max_us", "emg_frames", "emg_frame_step_us",
    "emg_gc_us",
    "done",
)


def write_payloads(rec, path: Path) -> int:
    """The recording's Myo mode 0x03 notifications, as the emulated armband sends them,
    16 bytes each back to back. Returns how many."""
    if rec.emg_mode != myo.EMG_RAW:
        raise ValueError(f"the front-end bench needs a raw (0x03) recording, got "
                         f"{rec.emg_mode:#x}")
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    replay.start(0, rec.emg_mode)
    notes = replay.due(replay.duration_us)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(p for _, _, p in notes))
    return len(notes)


def stage_package(package: Path, root: Path) -> Path:
    """A flash root whose package/ holds only what is flashed (manifest.json and the files
    it lists): with model.py beside it MicroPython would import the source, not the
    bytecode."""
    dst = root / "package"
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    manifest = json.loads((package / "manifest.json").read_text())
    for name in ("manifest.json", *manifest["files"]):
        shutil.copy2(package / name, dst / name)
    return root


def parse(stdout: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for line in stdout.splitlines():
        key, sep, value = line.partition("=")
        if sep and key and " " not in key:
            out[key] = float(value)
    return out


def run_pipeline(image: Path, root: Path, payloads: Path, heap: str,
                 env: dict[str, str] | None = None, timeout: float = 300) -> dict[str, float]:
    """tests/mp/bench_pipeline.py under MicroPython on the compiled image and `root`."""
    image, root, payloads = image.resolve(), root.resolve(), payloads.resolve()
    e = dict(os.environ)
    e.update(env or {})
    e["MICROPYPATH"] = os.pathsep.join([str(image), str(root / "package")])
    proc = subprocess.run(
        [str(MICROPYTHON), "-X", f"heapsize={heap}", str(SCRIPT), str(payloads), str(root)],
        cwd=root, env=e, capture_output=True, text=True, timeout=timeout,
    )
    if proc.returncode != 0:
        raise SystemExit(f"bench_pipeline.py failed ({proc.returncode}):\n"
                         f"{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    got = parse(proc.stdout)
    missing = [k for k in KEYS if k not in got]
    if got.get("emg_refused"):  # the EMG app refused the model: no EMG step figures
        missing = [k for k in missing if not k.startswith("emg_")]
    if missing:
        raise SystemExit(f"bench_pipeline.py gave no {missing}:\n{proc.stdout[-3000:]}")
    return got


def offline_opens(package: Path, split: demo.Split) -> tuple[int, int]:
    """(OPEN decisions, frames) of the same package and frames under CPython."""
    pkg = ev.load_package(package)
    X = train.frames(split.test, pkg.spec).X
    cmd = ev.offline_commands(pkg.score, pkg.manifest["open_index"], X, pkg.window,
                              pkg.l_open, pkg.l_close)
    return int(cmd.sum()), len(cmd)


def model_refusal(flash: Path) -> str | None:
    """The firmware's reason for refusing the model, from a flash root's event log."""
    log = flash / "events.log"
    lines = log.read_text().splitlines() if log.exists() else []
    refused = [ln.split("model refused: ", 1)[1] for ln in lines if "model refused" in ln]
    return refused[-1] if refused else None


def worst_package(session: str, profile: str, out: Path, seed: int) -> Path:
    """The costliest package training may ship for the profile: the time-domain features
    over the longest window cross-validation may choose, refreshed every frame, and a
    forest grown to the profile's limits (trees, depth, nodes), trained on the session's
    first halves with thresholds cross-validated."""
    from host import evidence, training
    tr_s, _ = evidence.within_split(demo.resolve(session))
    sp = featspec.spec(featspec.TD, max(training.RAW_WINDOWS), 2, features.DECIMATION)
    lim = th.Limits.for_profile(profile)
    streams = [ev.session_frames(tr_s, spec=sp)]
    tr = th.train(streams, lim, seed=seed, progress=False)
    X = streams[0].X[streams[0].labelled]
    y = streams[0].labels[streams[0].labelled].astype(np.int64)
    pkg = export_forest(tr.model, out, model_id=f"{session}-worst-s{seed}", profile=profile,
                        train_data=(X, y),
                        extra_manifest=cli.manifest_extra(
                            myo.EMG_RAW, tr.l_open, tr.l_close, spec=sp,
                            reference=dn.means([tr_s])))
    return pkg.dir


def run(session: str, profile: str, build: Path, trees: int | None, depth: int | None,
        seed: int, repeat: int, forest: str = "limits") -> dict:
    build.mkdir(parents=True, exist_ok=True)
    heap = HEAPS[profile]
    budget = profiles.PROFILES[profile]["heap"]

    # 3, 4: the model (worst case at the profile's limits, or the one training chooses),
    # flashed, and the session's second halves streamed through the HIL rig at the heap
    t0 = time.perf_counter()
    from host import evidence
    if forest == "limits":
        package = worst_package(session, profile, build / "hil" / "package", seed)
        hil = demo.replay(package, evidence.within_split(demo.resolve(session))[1],
                          build / "hil", profile, seed)
    else:
        hil = demo.run(session, profile, build / "hil", trees, depth, seed)
        package = build / "hil" / "package"
    t_hil = time.perf_counter() - t0
    image = build / "hil" / "image"

    # 1, 2: the demo's model.mpy and compiled image, its test stream, inside MicroPython
    split = demo.split_session(demo.DATA / session)
    payloads = build / "payloads.bin"
    n_payloads = write_payloads(split.test, payloads)
    root = stage_package(package, build / "root")
    t0 = time.perf_counter()
    mp = run_pipeline(image, root, payloads, heap, {"BENCH_REPEAT": str(repeat)})
    t_mp = time.perf_counter() - t0
    opens, frames = offline_opens(package, split)

    frame_us = (mp["intent_us_per_frame"] + 2 * mp["frontend_us_per_payload"]
                + 2 * mp["donning_map_us_per_payload"])
    period_us = 1e6 / config.DEFAULTS["control_hz"]
    frame_period_us = 1e6 / FRAME_HZ
    return {
        "profile": profile,
        "heap_size": heap,
        "model": hil["model"],
        "model_bytes": hil["model_bytes"],
        "forest": {k: json.loads((package / "manifest.json").read_text())[k]
                   for k in ("n_estimators", "max_depth", "n_nodes", "backend", "features")},
        "micropython": subprocess.run([str(MICROPYTHON), "-c", "import sys; print(sys.version)"],
                                      capture_output=True, text=True).stdout.strip(),
        "pipeline": {
            "payloads": int(mp["payloads"]), "frames": int(mp["frames"]),
            "payloads_written": n_payloads,
            "opens": int(mp.get("opens", -1)), "opens_cpython": opens, "frames_cpython": frames,
            "frontend_us_per_payload": mp["frontend_us_per_payload"],
            "intent_us_per_frame": mp["intent_us_per_frame"],
            "classify_us_per_frame": mp["classify_us_per_frame"],
            "filter_us_per_frame": mp["filter_us_per_frame"],
            "frame_total_us": frame_us,
            "intent_alloc_b_per_frame": mp["intent_alloc_b_per_frame"],
            "donning_map_us_per_payload": mp["donning_map_us_per_payload"],
            "features": int(mp["features"]),
            "repeat": repeat,
        },
        "control": {k: mp.get(k) for k in KEYS if k.startswith(("button_", "emg_"))},
        "emg_app_refused": model_refusal(root) if mp.get("emg_refused") else None,
        "hil": {
            "model_refused": model_refusal(build / "hil" / "flash"),
            "heap_peak": hil["heap_peak"], "heap_hw": hil["heap_hw"], "heap_budget": budget,
            "speed_x": hil["speed_x"], "session_s": hil["test_s"],
            "accuracy": hil["accuracy"], "offline_agreement": hil["offline_agreement"],
        },
        "ratios": {
            "frame_share": frame_us / frame_period_us,
            "step_button_share": mp["button_step_us"] / period_us,
            "step_emg_share": _share(mp.get("emg_step_us"), period_us),
            "step_emg_max_share": _share(mp.get("emg_step_max_us"), period_us),
            "heap_peak_share": hil["heap_peak"] / budget if hil["heap_peak"] else None,
            "heap_hw_share": hil["heap_hw"] / budget if hil["heap_hw"] else None,
        },
        "wall_s": {"hil_demo": round(t_hil, 2), "micropython_bench": round(t_mp, 2)},
    }


def _share(x: float | None, of: float) -> float | None:
    return None if x is None else x / of


def _num(x: float | None, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def table(r: dict) -> str:
    p, c, h, q = r["pipeline"], r["control"], r["hil"], r["ratios"]
    rows = [
        (f"pipeline (MicroPython, -X heapsize={r['heap_size']}, {p['frames']} frames, "
         f"best of {p['repeat']})", "", ""),
        (f"  model: {r['forest']['n_estimators']} trees, depth {r['forest']['max_depth']}, "
         f"{r['forest']['n_nodes']} nodes ({r['forest']['backend']}); features "
         f"{r['forest']['features'].get('kind', 'envelope')} x{p['features']}, window "
         f"{r['forest']['features'].get('window')}", "", ""),
        ("  front end: decode_raw + 2x features.push", f"{p['frontend_us_per_payload']:.1f}",
         "us/notification"),
        ("  donning map: decode_raw + 2x ChannelMap.apply",
         f"{p['donning_map_us_per_payload']:.1f}", "us/notification"),
        ("  Intent.step (classifier + median + thresholds)", f"{p['intent_us_per_frame']:.1f}",
         "us/frame"),
        ("    of which classifier (Classifier.p_open)", f"{p['classify_us_per_frame']:.1f}",
         "us/frame"),
        ("    of which median filter + thresholds", f"{p['filter_us_per_frame']:.1f}",
         "us/frame"),
        ("  per frame total (Intent.step + 2 notifications + their map)",
         f"{p['frame_total_us']:.1f}", "us/frame"),
        ("  Intent.step allocation", f"{p['intent_alloc_b_per_frame']:.0f}", "B/frame"),
        (f"control step App.step(now), FakeBoard ({_num(c['button_steps'], '.0f')} / "
         f"{_num(c['emg_steps'], '.0f')} steps after 1 s warm-up)", "", ""),
        ("  button mode, no model, load cell answering", _num(c["button_step_us"], ".1f"),
         f"us/step (max {_num(c['button_step_max_us'], '.0f')})"),
        ("  EMG mode, real model, 1 notification/step", _num(c["emg_step_us"], ".1f"),
         f"us/step (max {_num(c['emg_step_max_us'], '.0f')})"
         + (f"; app refused the model: {r['emg_app_refused']}" if r["emg_app_refused"] else "")),
        ("    steps that completed a frame", _num(c["emg_frame_step_us"], ".1f"), "us/step"),
        ("  housekeeping gc.collect every 100 steps (EMG)", _num(c["emg_gc_us"], ".0f"),
         "us/collection"),
        (f"HIL demo ({r['profile']}, {h['heap_budget']} B heap budget)", "", ""),
        ("  heap live peak after collect", f"{h['heap_peak']}",
         f"B ({_pct(q['heap_peak_share'])})"),
        ("  heap high water before collect", f"{h['heap_hw']}",
         f"B ({_pct(q['heap_hw_share'])})"),
        (f"  emulator speed, {h['session_s']:.1f} s session", f"{h['speed_x']}",
         "x real time"),
        ("  model in the HIL firmware", "refused" if h["model_refused"] else "loaded",
         h["model_refused"] or f"(accuracy {100 * h['accuracy']:.1f} %)"),
    ]
    w = max(len(a) for a, b, _ in rows if b)
    lines = [f"{a:<{w}}  {b:>9}  {u}" if b else a for a, b, u in rows]
    lines.append(
        f"summary: frame {p['frame_total_us']:.0f} us = {_pct(q['frame_share'])} of the 20 ms "
        f"frame period; EMG control step {_num(c['emg_step_us'], '.0f')} us = "
        f"{_pct(q['step_emg_share'])} of the 10 ms period (button {_pct(q['step_button_share'])}, "
        f"worst EMG step {_pct(q['step_emg_max_share'])}); heap peak "
        f"{_pct(q['heap_peak_share'])} of budget; emulator {h['speed_x']}x real time")
    if p["opens"] != p["opens_cpython"] or p["frames"] != p["frames_cpython"]:
        lines.append(f"warning: MicroPython decided OPEN on {p['opens']}/{p['frames']} frames, "
                     f"CPython on {p['opens_cpython']}/{p['frames_cpython']}")
    lines.append("(unix-port MicroPython on this host, not the MCU; figures, not limits)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", default="12345-1", help="myo-readings session folder")
    ap.add_argument("--profile", default="esp32s3", choices=sorted(profiles.PROFILES))
    ap.add_argument("--build", type=Path, default=Path("build/bench"))
    ap.add_argument("--forest", choices=["limits", "cv"], default="limits",
                    help="limits: the costliest model training may ship for the profile "
                         "(default); cv: the one training chooses for the session")
    ap.add_argument("--trees", type=int, help="with --forest cv: pin the trees")
    ap.add_argument("--depth", type=int, help="with --forest cv: cap the depth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="passes over the test frames")
    args = ap.parse_args(argv)
    r = run(args.session, args.profile, args.build, args.trees, args.depth, args.seed,
            args.repeat, args.forest)
    print(table(r))
    (args.build / "bench.json").write_text(json.dumps(r, indent=1))
    print(f"wrote {args.build / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
