"""Per-participant evidence on the public myo-readings data: within-session and
cross-session accuracy and correct events for open (wrist extension) against rest and fist.

    python -m host.evidence [--profile esp32s3] [--seed 0] [--out build/evidence]

Both use the workbench's own training (plain labelling, forest within the profile's
limits, L_O / L_C chosen by cross-validation over the training part's open/close cycles)
and offline evaluation on the firmware's intent code. The test stream is always the
wrist-extension file then the fist file (rest <-> open, then rest <-> fist: open against
rest and fist), as the demo streams it.

* within-session: train on the first half of each of the session's three files (rest,
  wrist extension, fist), test on the second halves of the extension and fist files;
* cross-session: train on a whole session (all three files), test on each of the
  participant's other two sessions (the armband was taken off and put back between
  sessions).

Class probabilities come from scikit-learn's ``predict_proba`` (batched) and then go
through the firmware's classifier adapter, median filter and thresholds; the generated
package's probabilities differ from these by an ulp at most (codegen/export.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from tqdm import tqdm

from host import datasets as ds
from host import evaluate as ev
from host import session as se
from host import thresholds as th

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"


def _stream(parts: list[ds.Recording], meta: dict[str, Any]) -> se.Session:
    return se.from_recording(ds.concat(parts), meta)


def within_split(folder: Path) -> tuple[se.Session, se.Session]:
    """(training session, test session) of one myo-readings session folder."""
    files = ds.load_myo_readings_session(folder)
    train, test = [], []
    for g in ds.MYO_READINGS_GESTURES:
        r = files[g]
        cut = r.duration_s / 2
        train.append(ds.slice_time(r, 0.0, cut))
        if g != ds.MYO_READINGS_REST:
            test.append(ds.slice_time(r, cut, r.duration_s + 1.0))
    meta = {"subject": folder.name.split("-")[0], "name": folder.name}
    return _stream(train, meta), _stream(test, meta)


def open_stream(folder: Path) -> se.Session:
    """The whole wrist-extension file, then the whole fist file."""
    files = ds.load_myo_readings_session(folder)
    return _stream([files[ds.MYO_READINGS_WRIST_EXTENSION], files[ds.MYO_READINGS_FIST]],
                   {"subject": folder.name.split("-")[0], "name": folder.name})


def train_on(session: se.Session, limits: th.Limits, seed: int) -> th.Trained:
    return th.train([ev.session_frames(session)], limits, seed=seed, progress=False)


def score_on(tr: th.Trained, session: se.Session) -> dict[str, Any]:
    fr = ev.session_frames(session)
    run = ev.run_intent_proba(tr.model.predict_proba(fr.X), tr.open_index, tr.l_open,
                              tr.l_close)
    m = ev.score(run.command, fr.labels, fr.t_s)
    return {"accuracy": m["accuracy"], "n_frames": m["n_frames"], "correct": m["n_correct"],
            "events": m["n_events"], "median_latency_s": m["median_latency_s"],
            "spurious_per_min": m["spurious_changes_per_min"],
            "l_open": tr.l_open, "l_close": tr.l_close}


def run(data: Path, profile: str, seed: int, progress: bool | None = None) -> dict[str, Any]:
    limits = th.Limits.for_profile(profile)
    folders = sorted(p for p in data.iterdir() if p.is_dir())
    by_part: dict[str, list[Path]] = defaultdict(list)
    for f in folders:
        by_part[f.name.split("-")[0]].append(f)
    within: list[dict[str, Any]] = []
    cross: list[dict[str, Any]] = []
    for f in tqdm(folders, desc="sessions", unit="session", disable=progress is False or None):
        part = f.name.split("-")[0]
        tr_s, te_s = within_split(f)
        within.append({"participant": part, "train": f.name, "test": f.name,
                       **score_on(train_on(tr_s, limits, seed), te_s)})
        whole = train_on(se.load_myo_folder(f), limits, seed)
        for g in by_part[part]:
            if g != f:
                cross.append({"participant": part, "train": f.name, "test": g.name,
                              **score_on(whole, open_stream(g))})
    return {"profile": profile, "limits": limits.as_dict(), "seed": seed,
            "within": within, "cross": cross,
            "summary": summarise(within, cross)}


def _agg(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = sum(r["n_frames"] for r in rows)
    return {"accuracy": sum(r["accuracy"] * r["n_frames"] for r in rows) / n if n else None,
            "correct": sum(r["correct"] for r in rows), "events": sum(r["events"] for r in rows),
            "runs": len(rows)}


def summarise(within: list[dict[str, Any]], cross: list[dict[str, Any]]) -> dict[str, Any]:
    parts = sorted({r["participant"] for r in within + cross})
    out = {p: {"within": _agg([r for r in within if r["participant"] == p]),
               "cross": _agg([r for r in cross if r["participant"] == p])} for p in parts}
    out["all"] = {"within": _agg(within), "cross": _agg(cross)}
    return out


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [
        "| participant | within-session accuracy | within correct events "
        "| cross-session accuracy | cross correct events |",
        "|---|---|---|---|---|",
    ]
    for p, v in s.items():
        w, c = v["within"], v["cross"]
        lines.append(f"| {p} | {100 * w['accuracy']:.1f} % | {w['correct']}/{w['events']} "
                     f"| {100 * c['accuracy']:.1f} % | {c['correct']}/{c['events']} |")
    lines += ["", "| train | test | accuracy | correct events | L_O | L_C |",
              "|---|---|---|---|---|---|"]
    for r in res["within"] + res["cross"]:
        lines.append(f"| {r['train']}{' (1st half)' if r['train'] == r['test'] else ''} "
                     f"| {r['test']}{' (2nd half)' if r['train'] == r['test'] else ''} "
                     f"| {100 * r['accuracy']:.1f} % | {r['correct']}/{r['events']} "
                     f"| {r['l_open'] / 1000:.2f} | {r['l_close'] / 1000:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA, help="myo-readings folder")
    ap.add_argument("--profile", default="esp32s3", help="board profile (forest limits)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("build/evidence"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(args.data, args.profile, args.seed)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "evidence.json").write_text(json.dumps(res, indent=1) + "\n")
    md = markdown(res)
    (args.out / "evidence.md").write_text(md)
    print(md)
    print(f"({res['seconds']} s; written to {args.out}/evidence.md and evidence.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
