"""The real-data check: train on one recording (or take a model package), flash an emulated
board, stream another recording into the firmware over the emulated Myo link at its
native rate, and score the commands the firmware issued with the paper's metrics -- frame
for frame equal to the offline evaluation of the same package on the same recording.

    python -m hil.demo --train 12345-1 --test 12345-2 [--donning] [--package DIR]
    python -m hil.demo --train session.csv --test roam.csv --calibration cal.session.csv
    python -m hil.demo --session 12345-1          (first half trains, second half tests)

TRAIN / TEST: a path in any format ``orthosis import`` reads (myo-readings folder or
gesture file, ROAM-EMG / ChatEMG CSV, ``*.session.csv``; raw 0x03 or envelope 0x01) or the
name of a shipped myo-readings session. Training is the workbench's own
(``host.training``: features, forest and thresholds by cross-validation); with
``--package`` that package is used as it is. ``--calibration`` gives the test donning's
calibration recording, ``--donning`` takes it from the test session itself as
``host.evidence`` does (its first rest + open and rest + fist cycles; the rest is
streamed): the host computes the device's channel map from it with ``core.donning`` and
writes it to the device's config.json.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path
from typing import Any

import numpy as np

from codegen import unixport
from codegen.export import export_forest
from codegen.measure import unix_march
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from host import donning as dn
from host import evaluate as ev
from host import package as hpackage
from host import session as se
from host import thresholds as th
from host import training
from host.data import DATA, Split, session_folder, split_session  # noqa: F401 (demo's API)
from host.datasets import OPEN, Recording
from host.evaluate import ground_truth, offline_commands  # noqa: F401 (also demo's API)
from host.firmware import use_firmware
from host.flash import build_image, install_emulated

use_firmware()
from core import myo  # noqa: E402

BOOT_TO_STREAM_S = 1.0  # boot, scan, connect, configure the armband: ~0.4 s, with margin


def manifest_extra() -> dict:
    """Feature spec and control parameters the package carries to the device: the paper's
    envelope, with the firmware's default thresholds (fixtures and `make flash`)."""
    return hpackage.default_manifest_extra()


def device_config(plant: PlantParams, stroke_mm: float, emg_mode: int = 0x03) -> dict:
    """What calibration writes to config.json for this emulated hand."""
    return dict(hpackage.device_config(stroke_mm, plant.counts_per_n), emg_mode=emg_mode)


# ----------------------------------------------------------------------------- inputs


def resolve(name: str) -> Path:
    """A path, or the name of a shipped myo-readings session."""
    p = Path(name)
    if p.exists():
        return p
    return session_folder(name)  # or one error saying where recordings were looked for


def load(name: str) -> se.Session:
    return se.load_any(resolve(name))


def donning_from_start(name: str) -> tuple[se.Session, se.Session]:
    """(calibration, test) of a shipped session met as a new donning (host.evidence)."""
    from host import evidence
    return evidence.donning_split(resolve(name))


def even(s: se.Session) -> se.Session:
    """Raw notifications carry sample pairs: an odd last sample would never be sent."""
    if s.rec.emg_mode == myo.EMG_RAW and len(s) % 2:
        from host import cuts
        return cuts.take(s, np.arange(len(s) - 1))
    return s


# ------------------------------------------------------------------------------ replay


def train_package(sessions: list[se.Session], out: Path, profile: str, seed: int = 0,
                  options: training.Options | None = None) -> Path:
    """The workbench's training (as `orthosis train`) into a package folder."""
    tr = training.train(sessions, th.Limits.for_profile(profile),
                        options or training.Options(seed=seed), progress=False)
    X = np.concatenate([s.X[s.labelled] for s in tr.streams])
    y = np.concatenate([s.labels[s.labelled] for s in tr.streams]).astype(np.int64)
    names = "+".join(s.name for s in sessions)
    pkg = export_forest(tr.model, out, model_id=f"{names}-s{seed}", profile=profile,
                        train_data=(X, y),
                        extra_manifest=hpackage.trained_extra(sessions[0].rec.emg_mode, tr,
                                                          {"sessions": [s.name for s in
                                                                        sessions]}))
    return pkg.dir


def replay(package: Path, test: se.Session, build: Path, profile: str, seed: int = 0,
           cmap: Any = None, interp: unixport.Interpreter | None = None) -> dict:
    """Flash the package, stream the test session into the firmware, compare with the
    offline evaluation frame for frame and score the firmware's commands. interp: the
    MicroPython to run the firmware in (default the emulator's, the 32-bit frozen build);
    another one gets the firmware as .mpy files compiled for it."""
    pkg = ev.load_package(package)
    test = even(test)
    rec = test.rec
    plant_params = PlantParams()
    cfg = device_config(plant_params, 20.0, rec.emg_mode)
    if cmap is not None and not cmap.identity:
        cfg.update(cmap.as_config(), donning_model=str(pkg.manifest["model_id"]))
    if interp is None:
        image = build_image("emu", build / "image")
    else:
        image = build_image("emu", build / "image", march=unix_march(interp),
                            frozen=interp.frozen)
    flash = install_emulated(image, build / "flash", pkg.dir, cfg)
    (flash / "events.log").unlink(missing_ok=True)
    src = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    rig = Rig(flash, Plant(plant_params, seed=seed), src, profile=profile)
    if interp is not None:  # what it runs, and so how it boots (frozen boot.py or the flash's)
        rig.micropython, rig.frozen = interp.path, interp.frozen
    rig.effort = _effort_from(rec, src)
    cpu0 = _cpu_s()
    res = rig.run(BOOT_TO_STREAM_S + rec.span_s + 0.5)
    rig_s, fw_s = (b - a for a, b in zip(cpu0, _cpu_s(), strict=True))
    offline = ev.evaluate(pkg, test, cmap=cmap)
    out = report(res, offline, pkg.manifest, rec)
    # the wall-clock speed depends on what else the machine runs; the CPU time the two
    # processes took does not (much): lockstep, they never run at once
    out["cpu_s"] = {"rig": round(rig_s, 3), "firmware": round(fw_s, 3)}
    out["speed_cpu_x"] = round(res.sim_s / (rig_s + fw_s), 1) if rig_s + fw_s > 0 else None
    return out


def _cpu_s() -> tuple[float, float]:
    """CPU seconds (user + system) of this process and of its finished children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def _effort_from(rec: Recording, src: Replay):
    """The subject tries to open while told to open (the plant feels the effort)."""
    def effort(t_us: int) -> tuple[float, float]:
        if src.t0_us is None or t_us < src.t0_us:
            return 0.0, 0.0
        i = min(int((t_us - src.t0_us) / 1e6 * rec.rate_hz), len(rec) - 1)
        return (0.3, 0.0) if rec.intent[i] == OPEN else (0.0, 0.0)
    return effort


def report(res: RunResult, offline: ev.Evaluation, manifest: dict, rec: Recording) -> dict:
    tel = res.telemetry
    if res.returncode not in (0, None) or len(tel) == 0:
        raise SystemExit("firmware run failed:\n" + "\n".join(res.console[-30:]))
    cmd = tel["command"].astype(np.int8)
    fr = offline.frames
    n = min(len(cmd), len(fr))
    same = {k: bool(len(cmd) == len(fr) and np.array_equal(tel[k].astype(np.int64),
                                                              getattr(offline.run, k)))
            for k in ("command", "p_open", "p_open2")}
    scored = ev.score(cmd[:n], fr.labels[:n], fr.t_s[:n])
    return {
        "model": manifest["model_id"],
        "backend": manifest["backend"],
        "features": manifest["features"],
        "median_window_s": manifest.get("median_window_s"),
        "l_open": manifest["l_open"], "l_close": manifest["l_close"],
        "model_bytes": sum(f["bytes"] for f in manifest["files"].values()),
        "test": offline.session.name,
        "emg_mode": rec.emg_mode,
        "rate_hz": rec.rate_hz,
        "test_s": round(rec.span_s, 2),
        "test_frames": int(len(cmd)),
        "offline_frames": int(len(fr)),
        "accuracy": scored["accuracy"],
        "events": scored["n_events"],
        "correct_events": scored["n_correct"],
        "summary": scored,
        "offline_summary": offline.metrics,
        "frame_for_frame": same,
        "offline_agreement": float(np.mean(cmd[:n] == offline.run.command[:n])) if n else 0.0,
        "donning": [ln.split("DONNING ", 1)[1] for ln in res.console if " DONNING " in ln],
        "heap_peak": res.heap_peak,
        "heap_hw": res.heap_hw,
        "speed_x": round(res.speed, 1),
        "faults_logged": res.lines(" FAULT "),
    }


def run(session: str, profile: str, build: Path, trees: int | None = None,
        depth: int | None = None, seed: int = 0,
        interp: unixport.Interpreter | None = None) -> dict:
    """Within one shipped session: the first halves train, the second halves stream (the
    old `make replay SESSION=...`). ``trees`` pins the forest (else cross-validated);
    interp as in :func:`replay`."""
    from host import evidence
    tr_s, te_s = evidence.within_split(resolve(session))
    opts = training.Options(seed=seed)
    if trees is not None:
        opts = training.Options(**{**opts.__dict__, "trees": (trees,), "base_trees": trees})
    lim = th.Limits.for_profile(profile)
    if depth is not None:
        lim = th.Limits(lim.trees, min(depth, lim.depth), lim.nodes)
    build.mkdir(parents=True, exist_ok=True)
    tr = training.train([tr_s], lim, opts, progress=False)
    X = np.concatenate([s.X[s.labelled] for s in tr.streams])
    y = np.concatenate([s.labels[s.labelled] for s in tr.streams]).astype(np.int64)
    pkg = export_forest(tr.model, build / "package", model_id=f"{session}-s{seed}",
                        profile=profile, train_data=(X, y),
                        extra_manifest=hpackage.trained_extra(tr_s.rec.emg_mode, tr))
    return replay(pkg.dir, te_s, build, profile, seed, interp=interp)


def print_report(out: dict) -> None:
    s = out["summary"]
    sp = out["features"]
    window = sp.get("window", sp.get("envelope_window"))
    print(f"model {out['model']}: {out['backend']} backend, {out['model_bytes']} bytes; "
          f"features {sp.get('kind', 'envelope')} window {window} "
          f"step {sp.get('step')}; median {out['median_window_s']} s; L_O={out['l_open']} "
          f"L_C={out['l_close']}")
    if out["donning"]:
        print(f"donning calibration on the device: {'; '.join(out['donning'])}")
    print(f"replayed {out['test']} ({out['test_s']} s, EMG mode {out['emg_mode']:#04x} at "
          f"{out['rate_hz']:.1f} Hz) into the firmware: {out['test_frames']} frames at "
          f"{out['speed_x']}x real time ({out['speed_cpu_x']}x on the CPU time the rig and "
          "the firmware took)")
    print(f"accuracy        {100 * out['accuracy']:.1f} %")
    print(f"correct events  {out['correct_events']}/{out['events']}")
    lat = s["median_latency_s"]
    print(f"median latency  {'n/a' if lat is None else f'{1000 * lat:.0f} ms'}")
    print(f"spurious/min    {s['spurious_changes_per_min']:.2f}")
    print(f"heap            live peak {out['heap_peak']} B, before-collect peak "
          f"{out['heap_hw']} B")
    ok = all(out["frame_for_frame"].values())
    print(f"offline == HIL  {'every frame' if ok else 'NO'} ({out['test_frames']} firmware / "
          f"{out['offline_frames']} offline frames; "
          + ", ".join(f"{k} {'equal' if v else 'differ'}" for k, v in
                      out["frame_for_frame"].items()) + ")")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", action="append", metavar="RECORDING",
                    help="training recording (path or shipped session name); repeatable")
    ap.add_argument("--test", metavar="RECORDING", help="the recording streamed to the device")
    ap.add_argument("--package", type=Path, help="a model package to use instead of training")
    ap.add_argument("--calibration", metavar="RECORDING",
                    help="the test donning's calibration recording (rest, open, close)")
    ap.add_argument("--donning", action="store_true",
                    help="calibrate the test donning from its own first cycles (shipped "
                         "sessions), as host.evidence does")
    ap.add_argument("--session", help="one shipped session: first halves train, second "
                                      "halves stream")
    ap.add_argument("--profile", default="esp32s3", choices=["esp32s3", "esp32"])
    ap.add_argument("--build", type=Path, default=Path("build/demo"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.build.mkdir(parents=True, exist_ok=True)
    if args.session and (args.test or args.train):
        ap.error("give --train (or --package) and --test, or --session")
    if args.test and not (args.train or args.package):
        ap.error("--test needs --train or --package")
    try:
        cal = None
        if args.test:
            if args.donning:
                cal, test = donning_from_start(args.test)
            else:
                test = load(args.test)
            train_sessions = [load(t) for t in args.train or []]
        else:  # one session: the first halves train, the second halves stream
            from host import evidence
            first, test = evidence.within_split(resolve(args.session or "12345-1"))
            train_sessions = [first]
        if args.calibration:
            cal = load(args.calibration)
        package = args.package or train_package(train_sessions, args.build / "package",
                                                args.profile, args.seed)
        cmap = None
        if cal is not None:
            pkg = ev.load_package(package)
            if pkg.reference is None:
                raise SystemExit(f"{package}: no donning reference to calibrate against")
            opts = pkg.manifest.get("donning") or {}
            cmap = dn.calibrate(pkg.reference, cal, opts.get("gains", "channel"),
                                opts.get("rotate", True))
        out = replay(package, test, args.build, args.profile, args.seed, cmap)
    except FileNotFoundError as e:  # no recordings there: say where, and how to point
        print(f"replay: {e}", file=sys.stderr)
        return 3
    print_report(out)
    (args.build / "report.json").write_text(json.dumps(out, indent=1, default=str))
    return 0 if all(out["frame_for_frame"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
