"""Benchmark of the training workbench: import + train + choose thresholds, for a 45 s
session (the paper's protocol, twice) and a 5 min session, on this machine.

    python -m host.bench_train [--build build/bench] [--profile esp32s3]

Both sessions are synthetic protocol sessions in the project's format (real Myo EMG of
myo-readings 12345-1, simulated device state; ``host.session.protocol_session``), written
to BUILD/train/ first. Timed, each in-process and from a cold start of the stage:

* import: ``load_any`` of the session file (parse + validate), then writing it back in
  the session format (what ``orthosis import`` does);
* train: ``host.training.train`` -- every candidate feature spec's frames (the
  firmware's feature code), cross-validation of the features, forest sizes and median
  filters over the cycles with their threshold grids, the final forest (everything
  ``orthosis train`` computes before writing);
* export: the model package (m2cgen + mpy-cross + the codegen budget check), reported
  separately: it is not part of "import + train + choose thresholds".

Reports, never judges: no figure is compared with a limit. Writes BUILD/train_bench.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from host import cli, training
from host import evaluate as ev
from host import package as hpackage
from host import session as se
from host import thresholds as th
from host.firmware import use_firmware

use_firmware()
from core import featspec  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"
SOURCE = "12345-1"
CASES = (("45 s", 2), ("5 min", 13))  # protocol repeats of 22.5 s


def _args(profile: str, seed: int) -> Any:
    return cli.parser().parse_args(["-q", "train", "x", "--out", "x", "--profile", profile,
                                    "--seed", str(seed)])


def bench_case(path: Path, profile: str, seed: int) -> dict[str, Any]:
    t = {}
    t0 = time.perf_counter()
    s = se.load_any(path)
    t["read_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        se.write_session(Path(d) / path.name, s)
        t["write_s"] = time.perf_counter() - t1
    t["import_s"] = t["read_s"] + t["write_s"]

    t1 = time.perf_counter()
    fr = ev.session_frames(s, spec=featspec.spec(featspec.TD))
    t["frames_s"] = time.perf_counter() - t1  # one candidate spec's frames
    limits = th.Limits.for_profile(profile)
    t1 = time.perf_counter()
    tr = training.train([s], limits, training.Options(seed=seed), progress=False)
    t["train_s"] = time.perf_counter() - t1  # every candidate: features, forest, filter
    t["import_train_thresholds_s"] = t["import_s"] + t["train_s"]

    # the same through the command's own code path, as a cross-check
    s2 = se.load_any(path)
    t1 = time.perf_counter()
    tr2, rep = cli.run_train([s2], _args(profile, seed))
    t["run_train_s"] = time.perf_counter() - t1

    from codegen.export import export_forest
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        pkg = export_forest(tr.model, Path(d) / "pkg", model_id="bench", profile=profile,
                            extra_manifest=hpackage.trained_extra(s.rec.emg_mode, tr, {}))
        t["export_s"] = time.perf_counter() - t1
        backend = pkg.backend
    model, cv, choice = tr.model, tr.cv, tr.choice
    points = tr.points
    return {
        "file": str(path), "duration_s": round(s.rec.duration_s, 1), "rows": len(s),
        "frames": len(fr), "cycles": len(cv.cycles), "folds": cv.folds, "grid_pairs": len(points),
        "l_open": choice.point.l_open, "l_close": choice.point.l_close,
        "cv_correct": f"{choice.point.correct}/{choice.point.events}",
        "n_nodes": int(sum(e.tree_.node_count for e in model.estimators_)),
        "backend": backend, "settings_tried": len(tr.search), "features": tr.spec,
        "trees": len(model.estimators_), "median_window_s": tr.median_window_s,
        "same_choice_via_cli": (tr.l_open, tr.l_close, tr.spec, tr.median_window_s) == (
            tr2.l_open, tr2.l_close, tr2.spec, tr2.median_window_s),
        "seconds": {k: round(v, 3) for k, v in t.items()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=Path("build/bench"))
    ap.add_argument("--profile", default="esp32s3")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = args.build / "train"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    results = []
    for label, repeats in CASES:
        path = out / f"protocol-{repeats}x{se.SUFFIX}"
        se.write_session(path, se.protocol_session(DATA / SOURCE, repeats=repeats))
        r = bench_case(path, args.profile, args.seed)
        r["case"] = label
        results.append(r)
    cores = len(__import__("os").sched_getaffinity(0))
    print(f"training workbench benchmark ({cores} CPU(s), profile {args.profile}, "
          f"seed {args.seed}; synthetic protocol sessions from myo-readings {SOURCE})")
    head = ("case", "session", "frames", "cycles", "import", "train+thresholds", "total",
            "(export)")
    print("  ".join(f"{h:>16}" for h in head))
    for r in results:
        s = r["seconds"]
        cells = (r["case"], f"{r['duration_s']:.0f} s", str(r["frames"]), str(r["cycles"]),
                 f"{s['import_s']:.2f} s", f"{s['train_s']:.2f} s",
                 f"{s['import_train_thresholds_s']:.2f} s", f"{s['export_s']:.2f} s")
        print("  ".join(f"{c:>16}" for c in cells))
    for r in results:
        s = r["seconds"]
        sp = r["features"]
        print(f"{r['case']}: read {s['read_s']:.2f} s, write {s['write_s']:.2f} s, one "
              f"spec's frames {s['frames_s']:.2f} s, {r['settings_tried']} settings "
              f"cross-validated ({r['folds']} folds, {r['grid_pairs']} threshold pairs for "
              f"the last) {s['train_s']:.2f} s; run_train {s['run_train_s']:.2f} s; chose "
              f"{sp['kind']} window {sp['window']} step {sp['step']}, {r['trees']} trees, "
              f"median {r['median_window_s']} s, L_O={r['l_open'] / 1000:.2f} "
              f"L_C={r['l_close'] / 1000:.2f} ({r['cv_correct']} cross-validated)"
              + ("" if r["same_choice_via_cli"] else "; warning: the CLI chose otherwise"))
    (args.build / "train_bench.json").write_text(json.dumps(
        {"profile": args.profile, "cpus": cores, "results": results}, indent=1,
        default=lambda o: o.item() if isinstance(o, np.generic) else str(o)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
