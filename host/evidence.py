"""Per-participant evidence on the public myo-readings data: this project's pipeline, the
paper's and an LDA peer, within-session and across sessions (a new session is a new
donning), on the same folds and the same metric code (``host.metrics``).

    python -m host.evidence [--data DIR] [--profile esp32s3] [--seed 0] [--out build/evidence]
                            [--pipelines project,paper,lda] [ablation options]

Every pipeline trains on the training part only and chooses all its settings by
cross-validation over that part's cycles (``host.training``, ``host.peers``); the test
part is only scored. The test stream is the wrist-extension file then the fist file (open
against rest, then rest against fist: a fist must not open the hand).

* within-session: train on the first half of each of the session's three files (rest,
  wrist extension, fist), test on the second halves of the extension and fist files (the
  same donning: no calibration);
* cross-session (leave-one-session-out pairs): train on a whole session (all three
  files), test on each of the participant's other two sessions. The armband was taken
  off and put back between sessions, so this project calibrates each test session's
  donning first (``core.donning``): 5 s of its rest file, its extension file's first rest
  + extension cycle and its fist file's first rest + fist cycle (10 s each) are the
  calibration, and the stream scored starts after them (at 10 s in both files). Every
  pipeline is scored on that same stream.

Ablation options replace one part of this project's pipeline (``--features envelope``,
``--gains none|global``, ``--no-rotate``, ``--forest fixed``, ``--margin 0``) and
``--rotate-test K`` rotates every cross-session test donning by K electrodes (what a band
put on K pods round would record). Class probabilities come from scikit-learn's
``predict_proba`` (batched) and then go through the firmware's classifier adapter,
median filter and thresholds; the package the CLI exports decides the same on every
frame (codegen/export.py checks it under MicroPython).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from host import datasets as ds
from host import donning as dn
from host import evaluate as ev
from host import metrics, peers, training
from host import session as se
from host import thresholds as th

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"
PIPELINES = ("project", "paper", "lda")
KINDS = ("within", "cross", "loso")
CAL_REST_S = 5.0  # of the rest file
CAL_CYCLE_S = 10.0  # first rest + gesture of the extension and fist files
GOALS = {"cross_correct": 0.92, "cross_latency_s": 0.35, "cross_spurious_per_min": 1.0,
         "within_correct": 0.97}


def _session(parts: list[ds.Recording], meta: dict[str, Any]) -> se.Session:
    return se.from_recording(ds.concat(parts), meta)


def _meta(folder: Path, suffix: str = "") -> dict[str, Any]:
    return {"subject": folder.name.split("-")[0], "name": folder.name + suffix}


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
    return _session(train, _meta(folder, " 1st half")), _session(test, _meta(folder, " 2nd half"))


def donning_split(folder: Path) -> tuple[se.Session, se.Session]:
    """(calibration, test stream) of a session met as a new donning (module docstring)."""
    files = ds.load_myo_readings_session(folder)
    ext, fist = files[ds.MYO_READINGS_WRIST_EXTENSION], files[ds.MYO_READINGS_FIST]
    cal = [ds.slice_time(files[ds.MYO_READINGS_REST], 0.0, CAL_REST_S),
           ds.slice_time(ext, 0.0, CAL_CYCLE_S), ds.slice_time(fist, 0.0, CAL_CYCLE_S)]
    test = [ds.slice_time(ext, CAL_CYCLE_S, ext.duration_s + 1.0),
            ds.slice_time(fist, CAL_CYCLE_S, fist.duration_s + 1.0)]
    return _session(cal, _meta(folder, " calibration")), _session(test, _meta(folder))


def whole(folder: Path) -> se.Session:
    return se.load_myo_folder(folder)


def onsets_ms(folder: Path) -> list[float]:
    """When the EMG itself changes after each label change of the wrist-extension file:
    the time from the change to the half-way point of the 8 channels' summed |x| (100 ms
    moving mean) between its level 1-2 s before and 1-2 s after. No classifier can be
    faster than the muscle; with a median filter of w frames the command follows about
    w / 2 frames later still. Negative: the participant moved before the cue."""
    r = ds.load_myo_readings_session(folder)[ds.MYO_READINGS_WRIST_EXTENSION]
    a = np.abs(r.emg.astype(np.float64)).sum(axis=1)
    k = max(1, int(round(0.1 * r.rate_hz)))
    m = np.convolve(a, np.ones(k) / k, mode="same")
    fs = r.rate_hz
    out = []
    for i in (np.flatnonzero(np.diff(r.labels)) + 1).tolist():
        lo, hi = i - int(2 * fs), i + int(2 * fs)
        if lo < 0 or hi > len(m):
            continue
        before, after = m[lo:i - int(fs)].mean(), m[i + int(fs):hi].mean()
        seg = m[i - int(fs):i + int(fs)]
        half = (before + after) / 2
        cross = np.flatnonzero(seg > half if after > before else seg < half)
        if cross.size:
            out.append(1000.0 * (int(cross[0]) - int(fs)) / fs)
    return out


# ------------------------------------------------------------------------- pipelines


Scorer = Callable[[se.Session, se.Session | None], dict[str, Any]]
WARMUP_S = 1.0  # longest feature window (0.2 s) + the median filter (0.5 s), with margin


def _start(test: se.Session) -> float:
    return float(test.rec.t_s[0]) + WARMUP_S


def _scored(cmd: np.ndarray, fr: ev.SessionFrames, start_s: float) -> dict[str, Any]:
    """Scores from ``start_s`` on: every pipeline's filter is full there whatever its
    feature window, so all are judged on the same frames and the same events."""
    keep = fr.t_s >= start_s - 1e-9
    m = ev.score(cmd[keep], fr.labels[keep], fr.t_s[keep])
    return {k: m[k] for k in ("n_frames", "duration_s", "accuracy", "n_events", "n_correct",
                              "latencies_s", "median_latency_s", "n_spurious_changes",
                              "spurious_changes_per_min", "confusion",
                              "n_sustained_spurious")}


def project(train: list[se.Session], profile: str, opts: training.Options,
            forest: str) -> tuple[dict[str, Any], Scorer]:
    limits = th.Limits.for_profile(profile)
    if forest == "fixed":  # the pre-issue-10 forest: 10 trees, depth 8, 800 nodes
        opts = training.Options(**{**opts.__dict__, "trees": (10,), "leaves": (40,),
                                   "base_trees": 10, "base_leaves": 40})
        limits = th.Limits(10, 8, 800)
    tr = training.train(train, limits, opts, progress=False)

    def score(test: se.Session, cal: se.Session | None) -> dict[str, Any]:
        cmap = None
        info: dict[str, Any] = {}
        if cal is not None and tr.reference is not None and (opts.gains != "none"
                                                              or opts.rotate):
            cmap = dn.calibrate(tr.reference, cal, opts.gains, opts.rotate)
            info = {"shift": cmap.shift, "gains": list(cmap.gains)}
        fr = ev.session_frames(test, "auto", tr.spec, cmap)
        run = ev.run_intent_proba(tr.model.predict_proba(fr.X), tr.open_index, tr.l_open,
                                  tr.l_close, tr.window)
        return {**_scored(run.command, fr, _start(test)), "donning": info}

    p = tr.choice.point
    setting = {"spec": tr.spec, "trees": len(tr.model.estimators_), "leaves": tr.leaves,
               "nodes": int(sum(t.tree_.node_count for t in tr.model.estimators_)),
               "l_open": tr.l_open, "l_close": tr.l_close,
               "median_window_s": tr.median_window_s, "cv_correct": p.correct,
               "cv_events": p.events, "warning": tr.choice.warning}
    return setting, score


def paper(train: list[se.Session], seed: int) -> tuple[dict[str, Any], Scorer]:
    tr = peers.paper_pipeline(train, seed=seed)

    def score(test: se.Session, cal: se.Session | None) -> dict[str, Any]:
        fr = ev.session_frames(test, "auto", tr.spec)
        run = ev.run_intent_proba(tr.model.predict_proba(fr.X), tr.open_index, tr.l_open,
                                  tr.l_close)
        return _scored(run.command, fr, _start(test))

    return {"spec": tr.spec, "trees": peers.PAPER_TREES, "l_open": tr.l_open,
            "l_close": tr.l_close, "warning": tr.choice.warning}, score


def lda(train: list[se.Session]) -> tuple[dict[str, Any], Scorer]:
    peer = peers.LdaPeer().fit(train)

    def score(test: se.Session, cal: se.Session | None) -> dict[str, Any]:
        cmd, fr = peer.commands(test)
        return _scored(cmd, fr, _start(test))

    return {"spec": peer.spec, "votes": peer.vote}, score


# ------------------------------------------------------------------------------- run


def _job(a: tuple) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """One training part (a session's first half, or a whole session) for every
    pipeline, scored on its test streams."""
    f, kind, others, tests, pipelines, profile, seed, opts, forest = a
    part = f.name.split("-")[0]
    targets: list[tuple[str, se.Session, se.Session | None]]
    if kind == "within":
        first, te_s = within_split(f)
        tr_s = [first]
        targets = [(f.name, te_s, None)]
    elif kind == "cross":
        tr_s = [whole(f)]
        targets = [(g.name, tests[g.name][1], tests[g.name][0]) for g in others if g != f]
    else:  # loso: the participant's other sessions train, f is the new donning
        tr_s = [whole(g) for g in others if g != f]
        targets = [(f.name, tests[f.name][1], tests[f.name][0])]
    rows, settings = [], []
    for name in pipelines:
        t0 = time.perf_counter()
        if name == "project":
            setting, scorer = project(tr_s, profile, opts, forest)
        elif name == "paper":
            setting, scorer = paper(tr_s, seed)
        else:
            setting, scorer = lda(tr_s)
        train_name = "+".join(t.name for t in tr_s) if kind == "loso" else f.name
        settings.append({"pipeline": name, "kind": kind, "train": train_name,
                         "seconds": round(time.perf_counter() - t0, 1), **setting})
        for test_name, test, cal in targets:
            rows.append({"pipeline": name, "participant": part, "kind": kind,
                         "train": train_name, "test": test_name, **scorer(test, cal)})
    return rows, settings


def run(data: Path, profile: str, seed: int, pipelines: tuple[str, ...],
        opts: training.Options, forest: str = "search", rotate_test: int = 0,
        progress: bool | None = None, n_jobs: int = 2,
        kinds: tuple[str, ...] = KINDS) -> dict[str, Any]:
    folders = sorted(p for p in data.iterdir() if p.is_dir())
    by_part: dict[str, list[Path]] = defaultdict(list)
    for f in folders:
        by_part[f.name.split("-")[0]].append(f)
    tests = {f.name: donning_split(f) for f in folders}
    if rotate_test:
        tests = {k: (dn.rotated(c, rotate_test), dn.rotated(t, rotate_test))
                 for k, (c, t) in tests.items()}
    jobs = [(f, kind, by_part[f.name.split("-")[0]]) for f in folders for kind in kinds]
    args = [(f, kind, others, tests, pipelines, profile, seed, opts, forest)
            for f, kind, others in jobs]
    rows: list[dict[str, Any]] = []
    settings: list[dict[str, Any]] = []
    bar = tqdm(total=len(jobs), desc="trainings", unit="train",
               disable=progress is False or None)
    if n_jobs > 1:
        import multiprocessing as mp
        with mp.get_context("fork").Pool(n_jobs) as pool:
            for r, st in pool.imap(_job, args):
                rows += r
                settings += st
                bar.update(1)
    else:
        for a in args:
            r, st = _job(a)
            rows += r
            settings += st
            bar.update(1)
    bar.close()
    onset = {p: float(np.median([v for f in fs for v in onsets_ms(f)]))
             for p, fs in by_part.items()}
    return {"profile": profile, "seed": seed, "pipelines": list(pipelines),
            "emg_onset_ms": onset,
            "options": {**opts.__dict__, "forest": forest, "rotate_test": rotate_test},
            "rows": rows, "settings": settings, "summary": summarise(rows)}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Pooled figures per pipeline, kind and participant (and over all participants)."""
    out: dict[str, Any] = {}
    keys = sorted({(r["pipeline"], r["kind"]) for r in rows})
    for pipe, kind in keys:
        sel = [r for r in rows if r["pipeline"] == pipe and r["kind"] == kind]
        parts = sorted({r["participant"] for r in sel})
        d = {p: metrics.pooled([r for r in sel if r["participant"] == p]) for p in parts}
        d["all"] = metrics.pooled(sel)
        for v in d.values():
            v.pop("latencies_s", None)
        out.setdefault(pipe, {})[kind] = d
    return out


def _cell(v: dict[str, Any]) -> str:
    lat = v["median_latency_s"]
    share = v["n_correct"] / v["n_events"] if v["n_events"] else float("nan")
    return (f"{v['n_correct']}/{v['n_events']} ({100 * share:.0f} %) | "
            f"{'n/a' if lat is None else f'{1000 * lat:.0f}'} | "
            f"{v['spurious_changes_per_min']:.2f} | {100 * v['accuracy']:.1f} %")


KIND_TITLES = {"cross": "Cross-session (train on one session, test each other session of "
                        "the participant: a new donning, calibrated)",
               "loso": "Leave one session out (train on the participant's other two "
                       "sessions, test the third: a new donning, calibrated)",
               "within": "Within-session (first halves train, second halves test)"}


def goals(res: dict[str, Any]) -> list[str]:
    """The issue's goals, each with its numbers and met / not met."""
    s = res["summary"]
    if "project" not in s:
        return []
    out = []
    for kind in ("cross", "loso"):
        d = s["project"].get(kind)
        if not d:
            continue
        parts = [p for p in d if p != "all"]
        for p in [*parts, "all"]:
            v = d[p]
            share = v["n_correct"] / v["n_events"]
            lat = v["median_latency_s"]
            ok = (share >= GOALS["cross_correct"] and lat is not None
                  and lat <= GOALS["cross_latency_s"]
                  and v["spurious_changes_per_min"] <= GOALS["cross_spurious_per_min"])
            out.append(f"- {kind} {p}: {100 * share:.1f} % events (goal >= 92 %), median "
                       f"latency {'n/a' if lat is None else f'{1000 * lat:.0f}'} ms (<= 350), "
                       f"{v['spurious_changes_per_min']:.2f} spurious/min (<= 1): "
                       f"{'met' if ok else 'NOT met'}")
        if "lda" in s and kind in s["lda"]:
            lda = s["lda"][kind]
            ahead = {p: (d[p]["n_correct"] > lda[p]["n_correct"]
                         and d[p]["spurious_changes_per_min"]
                         < lda[p]["spurious_changes_per_min"]) for p in [*parts, "all"]}
            n = sum(ahead[p] for p in parts)
            detail = "; ".join(f"{p} {d[p]['n_correct']} vs {lda[p]['n_correct']} events, "
                               f"{d[p]['spurious_changes_per_min']:.2f} vs "
                               f"{lda[p]['spurious_changes_per_min']:.2f}/min"
                               for p in [*parts, "all"])
            out.append(f"- {kind}: ahead of the LDA peer on correct events and spurious "
                       f"changes pooled: {'yes' if ahead['all'] else 'no'}; on {n} of "
                       f"{len(parts)} participants (goal: pooled and >= 3) -- {detail}")
    w = s["project"].get("within", {}).get("all")
    if w:
        share = w["n_correct"] / w["n_events"]
        out.append(f"- within-session pooled: {100 * share:.1f} % events (goal >= 97 %): "
                   f"{'met' if share >= GOALS['within_correct'] else 'NOT met'}")
    return out


def markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines: list[str] = []
    kinds = [k for k in ("cross", "loso", "within")
             if any(k in s.get(p, {}) for p in res["pipelines"])]
    for kind in kinds:
        lines += [f"### {KIND_TITLES[kind]}", "",
                  "| participant | pipeline | correct events | median latency (ms) "
                  "| spurious/min | accuracy |", "|---|---|---|---|---|---|"]
        parts = sorted({p for pipe in s.values() for p in pipe.get(kind, {})},
                       key=lambda p: (p == "all", p))
        for p in parts:
            for pipe in res["pipelines"]:
                v = s.get(pipe, {}).get(kind, {}).get(p)
                if v is not None:
                    lines.append(f"| {p} | {pipe} | {_cell(v)} |")
        lines.append("")
    g = goals(res)
    if g:
        lines += ["Goals (issue 10):", *g, ""]
    if res.get("emg_onset_ms"):
        lines += ["EMG onset after the label change (median over the extension files: the "
                  "muscle's own latency, before any classifier or filter): "
                  + ", ".join(f"{p} {v:.0f} ms" for p, v in sorted(res["emg_onset_ms"].items())),
                  ""]
    lines += ["| pipeline | kind | train | test | correct events | median latency (ms) "
              "| spurious/min | accuracy |", "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lat = r["median_latency_s"]
        lines.append(f"| {r['pipeline']} | {r['kind']} | {r['train']} | {r['test']} | "
                     f"{r['n_correct']}/{r['n_events']} | "
                     f"{'n/a' if lat is None else f'{1000 * lat:.0f}'} | "
                     f"{r['spurious_changes_per_min']:.2f} | {100 * r['accuracy']:.1f} % |")
    return "\n".join(lines) + "\n"


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA, help="myo-readings folder")
    ap.add_argument("--profile", default="esp32s3", help="board profile (forest limits)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("build/evidence"))
    ap.add_argument("--jobs", type=int, default=2, help="training processes (default 2)")
    ap.add_argument("--kinds", default=",".join(KINDS),
                    help=f"comma-separated subset of {','.join(KINDS)}")
    ap.add_argument("--pipelines", default=",".join(PIPELINES),
                    help=f"comma-separated subset of {','.join(PIPELINES)}")
    ab = ap.add_argument_group("ablation (this project's pipeline)")
    ab.add_argument("--features", choices=["td", "envelope"], default="td")
    ab.add_argument("--windows", type=_ints, default=training.RAW_WINDOWS,
                    help="raw-sample windows cross-validation may choose (comma-separated)")
    ab.add_argument("--steps", type=_ints, default=training.RAW_STEPS)
    defaults = training.Options()
    ab.add_argument("--gains", choices=list(dn.GAIN_MODES), default=defaults.gains)
    ab.add_argument("--no-rotate", action="store_true")
    ab.add_argument("--forest", choices=["search", "fixed"], default="search")
    ab.add_argument("--margin", type=int, default=defaults.margin)
    ab.add_argument("--median-windows", type=lambda t: tuple(float(v) for v in t.split(",")),
                    default=training.MEDIAN_WINDOWS_S,
                    help="median filter lengths (s) cross-validation may choose")
    ab.add_argument("--augment", type=int, default=defaults.augment,
                    help="simulated re-donnings added to the training frames")
    ab.add_argument("--donnings", type=int, default=defaults.donnings,
                    help="simulated other donnings every held-out cycle is also scored as")
    ab.add_argument("--rotate-test", type=int, default=0,
                    help="rotate every cross-session test donning by this many electrodes")
    args = ap.parse_args(argv)
    pipes = tuple(p for p in args.pipelines.split(",") if p)
    bad = [p for p in pipes if p not in PIPELINES]
    if bad:
        ap.error(f"unknown pipeline(s) {bad}")
    opts = training.Options(raw_kinds=(args.features,), raw_windows=args.windows,
                            raw_steps=args.steps, gains=args.gains,
                            rotate=not args.no_rotate, margin=args.margin, augment=args.augment,
                            median_windows_s=args.median_windows,
                            donnings=args.donnings,
                            seed=args.seed).validate()
    t0 = time.perf_counter()
    kinds = tuple(k for k in args.kinds.split(",") if k)
    if not kinds or any(k not in KINDS for k in kinds):
        ap.error(f"--kinds: a subset of {','.join(KINDS)}, got {args.kinds!r}")
    res = run(args.data, args.profile, args.seed, pipes, opts, args.forest, args.rotate_test,
              n_jobs=max(1, args.jobs), kinds=kinds)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    res["command"] = "python -m host.evidence " + " ".join(argv if argv is not None
                                                           else sys.argv[1:])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "evidence.json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    md = markdown(res)
    (args.out / "evidence.md").write_text(md)
    print(md)
    print(f"({res['seconds']} s; written to {args.out}/evidence.md and evidence.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
