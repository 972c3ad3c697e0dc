"""Per-operation figures of the firmware, in one run: pipeline, telemetry framing and
control step inside MicroPython, peak heap and emulator speed from the HIL demo.

    python -m hil.bench --profile esp32s3 --build build/bench [--forest limits|cv]

The model is the costliest package training may ship for the profile (time-domain
features over the longest window, a forest grown to the profile's limits; `--forest cv`:
the one training chooses for the session). Each figure on every interpreter there is,
side by side: the device's v1.28.0 as a 32-bit build with the firmware frozen in (the
device-representative column) and, while it exists, the 64-bit wrapper running the
firmware as .mpy files (labelled; it doubles small objects and loads code ~30 % larger).
Prints a table and writes BUILD/bench.json.
Reports, never judges: no figure here is checked against a wall-clock limit (they are
the unix port on this host, not the MCU). The heap figures are the firmware's own and
are shown against the profile's budget.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from codegen import unixport
from codegen.export import export_forest
from codegen.measure import unix_march
from hil import cost, demo
from hil.emg_source import Replay
from hil.rig import HEAPS
from host import donning as dn
from host import evaluate as ev
from host import package as hpackage
from host import session as se
from host import thresholds as th
from host import train
from host.firmware import use_firmware
from host.flash import build_image, plant_package

use_firmware()
from core import config, featspec, features, myo, profiles  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tests" / "mp" / "bench_pipeline.py"
FRAME_HZ = 50
ALLOC_STEPS = 100  # control steps whose allocation is counted, each on a collected heap

# what bench_pipeline.py prints, every one positive on a healthy run
KEYS = (
    "heap", "mpy", "payloads", "frames",
    "frontend_us_per_payload", "intent_us_per_frame", "classify_us_per_frame",
    "filter_us_per_frame", "donning_map_us_per_payload", "features",
    "framing_us_per_frame", "telemetry_pack_us", "link_send_us",
    "button_steps", "button_step_us", "button_step_max_us", "button_gc_us",
    "emg_steps", "emg_step_us", "emg_step_max_us", "emg_frames", "emg_frame_step_us",
    "emg_gc_us",
    "done",
)
# ... and these, which may be 0 (what the control step allocates: nothing, we hope)
ZERO_KEYS = ("intent_alloc_b_per_frame", "button_alloc_b_per_step", "emg_alloc_b_per_step",
             "emg_alloc_frames", "button_alloc_events", "emg_alloc_events")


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


FAKEBOARD_ID = "0102030405060708"  # tests/mp/fakeboard.py FakeBoard.DEVICE_ID: the board
# bench_pipeline runs the app on, which the package must be signed for


def stage_package(package: Path, root: Path) -> Path:
    """A flash root whose package/ holds what the device gets (the listed files and the
    manifest, signed with that root's own key for the bench's board): never the model.py
    beside them."""
    root.mkdir(parents=True, exist_ok=True)
    plant_package(root, package, device_id=FAKEBOARD_ID)
    return root


def parse(stdout: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for line in stdout.splitlines():
        key, sep, value = line.partition("=")
        if sep and key and " " not in key:
            out[key] = float(value)
    return out


def run_pipeline(image: Path, root: Path, payloads: Path, heap: str,
                 env: dict[str, str] | None = None, timeout: float = 300,
                 interp: unixport.Interpreter | None = None) -> dict[str, float]:
    """tests/mp/bench_pipeline.py under MicroPython (default: the emulator's) on the
    compiled image and `root`."""
    interp = interp or unixport.select()
    image, root, payloads = image.resolve(), root.resolve(), payloads.resolve()
    e = dict(os.environ)
    e.update(env or {})
    e["MICROPYPATH"] = os.pathsep.join([str(image), str(root / "package"), ".frozen"])
    proc = subprocess.run(
        [str(interp.path), "-X", f"heapsize={heap}", str(SCRIPT), str(payloads), str(root)],
        cwd=root, env=e, capture_output=True, text=True, timeout=timeout,
    )
    if proc.returncode != 0:
        raise SystemExit(f"bench_pipeline.py failed ({proc.returncode}):\n"
                         f"{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    got = parse(proc.stdout)
    missing = [k for k in KEYS + ZERO_KEYS if k not in got]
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


def worst_package(train_s: se.Session, profile: str, out: Path, seed: int) -> Path:
    """The costliest package training may ship for the profile: the time-domain features
    over the longest window cross-validation may choose, refreshed every frame, and a
    forest grown to the profile's limits (trees, depth, nodes), trained on `train_s` with
    thresholds cross-validated."""
    from host import training
    sp = featspec.spec(featspec.TD, max(training.RAW_WINDOWS), 2, features.DECIMATION)
    lim = th.Limits.for_profile(profile)
    streams = [ev.session_frames(train_s, spec=sp)]
    tr = th.train(streams, lim, seed=seed, progress=False)
    X = streams[0].X[streams[0].labelled]
    y = streams[0].labels[streams[0].labelled].astype(np.int64)
    pkg = export_forest(tr.model, out, model_id=f"{train_s.name}-worst-s{seed}",
                        profile=profile, train_data=(X, y),
                        extra_manifest=hpackage.manifest_extra(
                            myo.EMG_RAW, tr.l_open, tr.l_close, spec=sp,
                            reference=dn.means([train_s])))
    return pkg.dir


def chosen_package(train_s: se.Session, profile: str, out: Path, trees: int | None,
                   depth: int | None, seed: int) -> Path:
    """The package the workbench's training chooses for `train_s` (``trees`` pins the
    forest, ``depth`` caps it), as `orthosis train` and `make replay` build it."""
    from host import training
    opts = training.Options(seed=seed)
    if trees is not None:
        opts = training.Options(**{**opts.__dict__, "trees": (trees,), "base_trees": trees})
    lim = th.Limits.for_profile(profile)
    if depth is not None:
        lim = th.Limits(lim.trees, min(depth, lim.depth), lim.nodes)
    tr = training.train([train_s], lim, opts, progress=False)
    X = np.concatenate([s.X[s.labelled] for s in tr.streams])
    y = np.concatenate([s.labels[s.labelled] for s in tr.streams]).astype(np.int64)
    return export_forest(tr.model, out, model_id=f"{train_s.name}-s{seed}", profile=profile,
                         train_data=(X, y),
                         extra_manifest=hpackage.trained_extra(train_s.rec.emg_mode, tr)).dir


def run(session: str, profile: str, build: Path, trees: int | None, depth: int | None,
        seed: int, repeat: int, forest: str = "limits") -> dict:
    """The figures on every interpreter (unixport.interpreters(): the 32-bit frozen build
    first), with the same package, stream and heap. forest: "limits", the costliest model
    training may ship for the profile (worst_package); "cv", the one training chooses for
    the session's first halves (chosen_package)."""
    from host import evidence
    build.mkdir(parents=True, exist_ok=True)
    split = demo.split_session(demo.DATA / session)
    train_s, test_s = evidence.within_split(demo.session_folder(session))
    t0 = time.perf_counter()
    if forest == "limits":
        package = worst_package(train_s, profile, build / "package", seed)
    else:
        package = chosen_package(train_s, profile, build / "package", trees, depth, seed)
    t_train = time.perf_counter() - t0
    payloads = build / "payloads.bin"
    n_payloads = write_payloads(split.test, payloads)
    runs = []
    for k, interp in enumerate(unixport.interpreters()):
        runs.append(run_on(interp, build / ("" if k == 0 else f"{interp.bits}-bit"), package,
                           test_s, profile, seed, repeat, split, payloads, n_payloads))
    manifest = json.loads((package / "manifest.json").read_text())
    return {"profile": profile, "heap_size": HEAPS[profile], "train_s": round(t_train, 1),
            "forest": {k: manifest[k] for k in ("n_estimators", "max_depth", "n_nodes",
                                                "backend", "features")},
            "runs": runs}


def run_on(interp: unixport.Interpreter, build: Path, package: Path, test_s: se.Session,
           profile: str, seed: int, repeat: int, split: demo.Split, payloads: Path,
           n_payloads: int) -> dict:
    heap = HEAPS[profile]
    budget = profiles.PROFILES[profile]["heap"]

    # 3, 4: the package flashed (image, signed install) and the session's second halves
    # streamed through the HIL rig at the profile's heap
    t0 = time.perf_counter()
    hil = demo.replay(package, test_s, build / "hil", profile, seed, interp=interp)
    t_hil = time.perf_counter() - t0

    # 1, 2: the package and the firmware as this interpreter runs it, the test stream,
    # inside MicroPython
    image = build_image("emu", build / "image-bench", march=unix_march(interp),
                        frozen=interp.frozen)
    root = stage_package(package, build / "root")
    t0 = time.perf_counter()
    mp = run_pipeline(image, root, payloads, heap, {"BENCH_REPEAT": str(repeat),
                                                    "BENCH_ALLOC_STEPS": str(ALLOC_STEPS)},
                      interp=interp)
    t_mp = time.perf_counter() - t0
    opens, frames = offline_opens(package, split)

    frame_us = (mp["intent_us_per_frame"] + 2 * mp["frontend_us_per_payload"]
                + 2 * mp["donning_map_us_per_payload"])
    period_us = 1e6 / config.DEFAULTS["control_hz"]
    frame_period_us = 1e6 / FRAME_HZ
    return {
        "interpreter": interp.label,
        "bits": interp.bits,
        "profile": profile,
        "heap_size": heap,
        "model": hil["model"],
        "model_bytes": hil["model_bytes"],
        "backend": hil["backend"],
        "micropython": subprocess.run([str(interp.path), "-c", "import sys; print(sys.version)"],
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
            "framing_us_per_frame": mp["framing_us_per_frame"],
            "telemetry_pack_us": mp["telemetry_pack_us"],
            "link_send_us": mp["link_send_us"],
            "repeat": repeat,
        },
        "control": {k: mp.get(k) for k in KEYS + ZERO_KEYS if k.startswith(("button_", "emg_"))},
        "emg_app_refused": model_refusal(root) if mp.get("emg_refused") else None,
        "hil": {
            "model_refused": model_refusal(build / "hil" / "flash"),
            "heap_peak": hil["heap_peak"], "heap_hw": hil["heap_hw"], "heap_budget": budget,
            "speed_x": hil["speed_x"], "speed_cpu_x": hil["speed_cpu_x"],
            "cpu_s": hil["cpu_s"], "session_s": hil["test_s"],
            "accuracy": hil["accuracy"], "offline_agreement": hil["offline_agreement"],
            "frame_for_frame": hil["frame_for_frame"],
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


def _column(r: dict) -> list[str | None]:
    """One interpreter's figures, in the order of table()'s rows (None: a heading)."""
    p, c, h, q = r["pipeline"], r["control"], r["hil"], r["ratios"]
    refused = r["emg_app_refused"]
    frames = c.get("emg_alloc_frames")  # frames the probed EMG steps completed
    classifier = None if frames is None else p["intent_alloc_b_per_frame"] * frames / ALLOC_STEPS
    return [
        None,
        f"{p['frontend_us_per_payload']:.1f}",
        f"{p['donning_map_us_per_payload']:.1f}",
        f"{p['intent_us_per_frame']:.1f}",
        f"{p['classify_us_per_frame']:.1f}",
        f"{p['filter_us_per_frame']:.1f}",
        f"{p['frame_total_us']:.1f}",
        f"{p['intent_alloc_b_per_frame']:.0f}",
        f"{p['framing_us_per_frame']:.2f}",
        f"{p['telemetry_pack_us']:.2f}",
        f"{p['link_send_us']:.2f}",
        None,
        f"{_num(c['button_step_us'], '.1f')} ({_num(c['button_step_max_us'], '.0f')})",
        _num(c["button_alloc_b_per_step"], ".0f"),
        "refused" if refused else
        f"{_num(c['emg_step_us'], '.1f')} ({_num(c['emg_step_max_us'], '.0f')})",
        _num(c["emg_frame_step_us"], ".1f"),
        _num(c["emg_alloc_b_per_step"], ".0f"),
        _num(classifier, ".0f"),
        _num(c["emg_gc_us"], ".0f"),
        None,
        f"{h['heap_peak']} ({_pct(q['heap_peak_share'])})",
        f"{h['heap_hw']} ({_pct(q['heap_hw_share'])})",
        f"{h['speed_x']}",
        f"{_num(h['speed_cpu_x'], '.1f')} "
        f"({h['cpu_s']['rig']:.2f} + {h['cpu_s']['firmware']:.2f} s)",
        "refused" if h["model_refused"] else f"{100 * h['accuracy']:.1f} %",
        "every frame" if all(h["frame_for_frame"].values()) else "NO",
    ]


def table(r: dict) -> str:
    runs = r["runs"]
    first = runs[0]
    p = first["pipeline"]
    f = r["forest"]
    sp = f["features"]
    rows = [
        (f"pipeline (-X heapsize={r['heap_size']}, {p['frames']} frames, best of "
         f"{p['repeat']}; model: {f['n_estimators']} trees, depth {f['max_depth']}, "
         f"{f['n_nodes']} nodes, {first['backend']}; features {sp.get('kind', 'envelope')} "
         f"x{p['features']}, window {sp.get('window', sp.get('envelope_window'))}, step "
         f"{sp.get('step')})", ""),
        ("  front end: decode_raw + 2x the package's features.push", "us/notification"),
        ("  donning map: decode_raw + 2x ChannelMap.apply", "us/notification"),
        ("  Intent.step (classifier + median + thresholds)", "us/frame"),
        ("    of which classifier (Classifier.p_open)", "us/frame"),
        ("    of which median filter + thresholds", "us/frame"),
        ("  per frame total (Intent.step + 2 notifications + their map)", "us/frame"),
        ("  Intent.step allocation", "B/frame"),
        ("  telemetry framing: Telemetry.pack + Link.send", "us/frame"),
        ("    of which Telemetry.pack", "us/frame"),
        ("    of which Link.send (CRC-16, COBS, TX ring)", "us/frame"),
        ("control step App.step(now), FakeBoard (steps after 1 s warm-up)", ""),
        ("  button mode, no model, load cell answering", "us/step (max)"),
        ("  button mode allocation", "B/step"),
        ("  EMG mode, real model, 1 notification/step", "us/step (max)"),
        ("    steps that completed a frame", "us/step"),
        ("  EMG mode allocation", "B/step"),
        ("    of which the classifier (Intent.step's, above)", "B/step"),
        ("  housekeeping gc.collect every 100 steps (EMG)", "us/collection"),
        (f"HIL demo ({r['profile']}, {runs[0]['hil']['heap_budget']} B heap budget, "
         f"{runs[0]['hil']['session_s']:.1f} s session)", ""),
        ("  heap live peak after collect", "B (share of budget)"),
        ("  heap high water before collect", "B (share of budget)"),
        ("  emulator speed (wall clock: the machine's load counts)", "x real time"),
        ("  ... on the CPU time it took (rig + firmware)", "x real time (s)"),
        ("  model in the HIL firmware (accuracy)", ""),
        ("  HIL commands and probabilities = offline evaluation", ""),
    ]
    cols = [_column(x) for x in runs]
    heads = [("32-bit (device)" if x["bits"] == 32 else f"{x['bits']}-bit (labelled)")
             for x in runs]
    w = max(len(a) for a, _ in rows)
    cw = [max(len(h), *(len(v) for v in col if v)) for h, col in zip(heads, cols, strict=True)]
    lines = [" " * w + "".join(f"  {h:>{n}}" for h, n in zip(heads, cw, strict=True))]
    for i, (label, unit) in enumerate(rows):
        vals = [col[i] for col in cols]
        if vals[0] is None:
            lines.append(label)
            continue
        lines.append(f"{label:<{w}}" + "".join(f"  {v:>{n}}" for v, n in zip(vals, cw,
                                                                           strict=True))
                     + f"  {unit}")
    for x in runs:
        q, c, h = x["ratios"], x["control"], x["hil"]
        pp = x["pipeline"]
        lines.append(
            f"summary ({x['interpreter']}): frame {pp['frame_total_us']:.0f} us = "
            f"{_pct(q['frame_share'])} of the 20 ms frame period; EMG control step "
            f"{_num(c['emg_step_us'], '.0f')} us = {_pct(q['step_emg_share'])} of the 10 ms "
            f"period (button {_pct(q['step_button_share'])}, worst EMG step "
            f"{_pct(q['step_emg_max_share'])}); heap peak {_pct(q['heap_peak_share'])} of "
            f"budget; emulator {h['speed_x']}x real time ({_num(h['speed_cpu_x'], '.0f')}x on "
            f"its CPU time)")
        k = cost.FACTOR_32 if "32-bit" in x["interpreter"] else cost.FACTOR_64
        step = c["emg_step_us"]
        lines.append(
            f"  on the ESP32-S3 by the cost model ({k:.0f}x this host, hil/cost.py): frame "
            f"{pp['frame_total_us'] * k / 1000:.1f} ms = "
            f"{_pct(pp['frame_total_us'] * k / 20000)} of its period; EMG control step "
            + ("n/a" if step is None else
               f"{step * k / 1000:.1f} ms = {_pct(step * k / 10000)} of its period"))
        if pp["opens"] != pp["opens_cpython"] or pp["frames"] != pp["frames_cpython"]:
            lines.append(f"warning ({x['interpreter']}): MicroPython decided OPEN on "
                         f"{pp['opens']}/{pp['frames']} frames, CPython on "
                         f"{pp['opens_cpython']}/{pp['frames_cpython']}")
        if x["emg_app_refused"]:
            lines.append(f"({x['interpreter']}: the EMG app refused the model: "
                         f"{x['emg_app_refused']})")
        if h["model_refused"]:
            lines.append(f"({x['interpreter']}: the HIL firmware refused the model: "
                         f"{h['model_refused']})")
    lines.append("(unix-port MicroPython on this host, not the MCU; figures, not limits; "
                 "32-bit: v1.28.0 with the firmware frozen in, the device-representative "
                 "figures; 64-bit: the wrapper, .mpy files on the flash, for comparison)")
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
