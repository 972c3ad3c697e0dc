"""``orthosis``: the host training workbench (import, train, evaluate, report).

Exit codes (stable, for scripts):

    0  success
    1  unexpected internal error (a bug: please report the traceback)
    2  command-line usage error
    3  malformed input file (the message names file and line)
    4  input refused: well formed but unusable (single class, too few cycles, EMG mode
       mismatch, limits above the board profile, ...), or the device refused (no or
       wrong key file, not in a state to do it)
    5  output not written: it exists (use --force) or cannot be written
    6  device unreachable: no such port, no answer, unplugged or lost mid-way, no BLE
       adapter or armband
  130  interrupted (Ctrl-C) or stopped; the device is back in its previous mode

On any non-zero exit nothing is written: every output is assembled in a temporary
location beside its destination and moved into place only when complete.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from host import evaluate as ev
from host import labels as lb
from host import session as se
from host.datasets import RecordingError
from host.errors import OutputError
from host.evaluate import Refused
from host.firmware import use_firmware
from host.package import (
    manifest_extra,  # noqa: F401  (cli.manifest_extra: its API)
    trained_extra,
)

use_firmware()
from core import featspec, intent, profiles  # noqa: E402

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INPUT = 3
EXIT_REFUSED = 4
EXIT_OUTPUT = 5
EXIT_DEVICE = 6
EXIT_INTERRUPTED = 130

EXIT_CODES = __doc__.split("Exit codes (stable, for scripts):")[1].split("On any")[0]


DEFAULT_FOLDS = 6  # host.thresholds.DEFAULT_FOLDS (kept here: sklearn loads lazily)


def _th() -> Any:
    """host.thresholds, imported on first use (it loads scikit-learn, ~1 s)."""
    from host import thresholds
    return thresholds


def _rp() -> Any:
    """host.report, imported on first use (it loads matplotlib)."""
    from host import report
    return report


def _say(msg: str) -> None:
    print(msg, flush=True)


def _err_plain(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _err(msg: str) -> None:
    print(f"orthosis: error: {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ output


@contextmanager
def staged_dir(dest: Path, force: bool) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``dest``; on success it becomes ``dest``
    (replacing it only with ``force``), on failure it vanishes."""
    dest = Path(dest)
    if dest.exists() and not force:
        raise OutputError(f"{dest}: already exists (use --force to replace it)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            old = dest.with_name(f".{dest.name}.old-{os.getpid()}")
            os.replace(dest, old)
            os.replace(tmp, dest)
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink()
        else:
            os.replace(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _permille(x: float | None, name: str) -> int | None:
    if x is None:
        return None
    if not 0.0 <= x <= 1.0:
        raise Refused(f"{name} must be a fraction in 0..1 (e.g. 0.65), got {x}")
    return int(round(x * intent.Q))


def _unique(names: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}-{k + 1}")
    return out


def _progress(args: argparse.Namespace) -> bool | None:
    return False if args.quiet else None


# ------------------------------------------------------------------------------ import


def _expand(src: Path) -> list[Path]:
    """A folder of session folders (e.g. the myo-readings root) stands for its sessions."""
    if src.is_dir() and not any((src / f"{g}.txt").is_file() for g in (0, 2, 7)) \
            and not list(src.glob(f"*{se.SUFFIX}")):
        subs = sorted(p for p in src.iterdir() if p.is_dir() and all(
            (p / f"{g}.txt").is_file() for g in (0, 2, 7)))
        if subs:
            return subs
    return [src]


def _meta_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out = {}
    for key in ("subject", "arm", "armband_orientation", "date", "firmware_version",
                "model_version"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    return out


def _load_all(paths: Sequence[Path], meta: dict[str, Any] | None = None,
              progress: bool | None = None) -> list[se.Session]:
    from tqdm import tqdm
    srcs = [p for src in paths for p in _expand(Path(src))]
    return [se.load_any(p, meta) for p in tqdm(srcs, desc="reading", unit="session",
                                               leave=False, disable=_disable(progress, srcs))]


def _disable(progress: bool | None, items: Sequence[Any]) -> bool | None:
    """tqdm's ``disable``: off with -q or for nothing to iterate, else only on a terminal."""
    return True if progress is False or not items else None


def _describe(s: se.Session) -> str:
    """What import detected: rows (and rows folded into repeated frames), the time the
    rows span, the EMG mode (0x01 envelope / 0x03 raw) and the rate: the typical step's
    and, where they differ (dropped frames), the mean over the span."""
    r = s.rec
    n_open = int(np.sum(s.instruction == lb.INSTRUCTION_CODES["open"]))
    dev = "with device" if s.has_device else "no device"
    mode = {0x01: "envelope", 0x03: "raw"}.get(r.emg_mode, "?")
    folded = f" ({r.folded_rows} repeated rows folded)" if r.folded_rows else ""
    rate = f"{r.rate_hz:.1f} Hz"
    if abs(r.mean_rate_hz - r.rate_hz) > 0.005 * r.rate_hz:
        rate += f" typical step, {r.mean_rate_hz:.1f} Hz mean"
    return (f"{s.name}: subject {s.subject}, {len(s)} rows{folded}, {r.span_s:.1f} s, "
            f"EMG mode {r.emg_mode:#04x} ({mode}) at {rate}, {dev}, "
            f"{100 * n_open / max(1, len(s)):.0f} % open instruction")


def cmd_import(args: argparse.Namespace) -> int:
    sessions = _load_all(args.sources, _meta_overrides(args), _progress(args))
    for s in sessions:
        _say(f"ok  {_describe(s)}")
        if s.rec.note and "interrupted write" in s.rec.note:
            _say(f"    note: {s.rec.note}")
    if args.out is None:
        _say(f"{len(sessions)} session(s) valid; nothing written (no --out)")
        return EXIT_OK
    out = Path(args.out)
    names = _unique([s.name for s in sessions])
    targets = [out / f"{n}{se.SUFFIX}" for n in names]
    clash = [t for t in targets if t.exists()]
    if clash and not args.force:
        raise OutputError(f"{clash[0]}: already exists (use --force to replace it)")
    texts = [se.dumps(s) for s in sessions]  # everything serialises before anything is written
    out.mkdir(parents=True, exist_ok=True)
    staged: list[tuple[Path, Path]] = []
    try:
        for t, text in zip(targets, texts, strict=True):
            fd, name = tempfile.mkstemp(prefix=".tmp-", suffix=se.SUFFIX, dir=out)
            with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
                f.write(text)
            staged.append((Path(name), t))
        for tmp, t in staged:
            os.replace(tmp, t)
            _say(f"wrote {t}")
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    return EXIT_OK


# ------------------------------------------------------------------------------- train


def _limits(args: argparse.Namespace) -> Any:
    th = _th()
    prof = th.Limits.for_profile(args.profile)
    want = th.Limits(args.trees or prof.trees, args.depth or prof.depth, args.nodes or prof.nodes)
    if not want.within(prof):
        raise Refused(f"forest {want.as_dict()} exceeds the {args.profile} profile's "
                         f"limits {prof.as_dict()}: it would not fit the device")
    if min(want.trees, want.depth, want.nodes) < 1:
        raise Refused(f"forest limits must be positive, got {want.as_dict()}")
    return want


def _frames(sessions: Sequence[se.Session], scheme: str) -> list[ev.SessionFrames]:
    modes = {s.rec.emg_mode for s in sessions}
    if len(modes) != 1:
        raise Refused(f"cannot train on a mix of EMG modes {sorted(modes)}")
    return [ev.session_frames(s, scheme) for s in sessions]


def _model_id(sessions: Sequence[se.Session], tr: Any) -> str:
    h = hashlib.sha256()
    for s in tr.streams:
        h.update(s.X.tobytes())
        h.update(s.labels.tobytes())
    h.update(f"{tr.limits}{tr.seed}{tr.l_open}{tr.l_close}{sorted(tr.spec.items())}".encode())
    subjects = "+".join(sorted({s.subject for s in sessions}))
    return (f"{subjects}-rf{tr.limits.trees}d{tr.limits.depth}n{tr.limits.nodes}"
            f"s{tr.seed}-{h.hexdigest()[:8]}")


def training_report(sessions: Sequence[se.Session], tr: Any, profile: str,
                    model_id: str, forest: dict[str, int], seconds: float) -> dict[str, Any]:
    th = _th()
    labs = np.concatenate([s.labels for s in tr.streams])
    point = tr.choice.point
    return {
        "model_id": model_id,
        "profile": profile,
        "limits": tr.limits.as_dict(),
        "seed": tr.seed,
        "forest": forest,
        "sessions": [{"name": s.name, "source": s.rec.source, "subject": s.subject,
                      "labelling": f.scheme, "rows": len(s), "frames": len(f),
                      "duration_s": s.rec.duration_s, "cycles": len(th.cycle_bounds(f.labels))}
                     for s, f in zip(sessions, tr.streams, strict=True)],
        "frames": {"labelled": int(np.sum(labs != lb.UNLABELLED)),
                   "open": int(np.sum(labs == 1)), "close": int(np.sum(labs == 0)),
                   "unlabelled": int(np.sum(labs == lb.UNLABELLED))},
        "cv": {"cycles": sum(1 for h in tr.cv.cycles if h.variant == 0),
               "folds": tr.cv.folds, "training_frames_per_fold": tr.cv.fold_sizes,
               "donnings": max((h.variant for h in tr.cv.cycles), default=0)},
        "features": tr.spec,
        "search": tr.search,
        "donning_reference": tr.reference,
        "thresholds": {
            "l_open": tr.l_open / intent.Q, "l_close": tr.l_close / intent.Q,
            "l_open_permille": tr.l_open, "l_close_permille": tr.l_close,
            "l_open_source": tr.l_open_source, "l_close_source": tr.l_close_source,
            "reason": tr.choice.reason, "feasible_pairs": tr.choice.feasible,
            "warning": tr.choice.warning,
            "chosen": point.as_dict(), "grid": [p.as_dict() for p in tr.points],
        },
        "seconds": round(seconds, 3),
    }


def _options(args: argparse.Namespace, emg_mode: int) -> Any:
    """What cross-validation may choose from, narrowed by the command line."""
    from host import training
    o = training.Options()
    kw: dict[str, Any] = {"seed": args.seed, "folds": args.folds}
    if args.features == "paper":
        kw.update(raw_kinds=(featspec.ENVELOPE,), frame_kinds=(featspec.FRAME,))
    if args.window is not None:
        kw["raw_windows" if emg_mode == featspec.EMG_RAW else "frame_windows"] = (args.window,)
    if args.step is not None:
        kw["raw_steps"] = (args.step,)
    if args.trees is not None:
        kw["trees"] = tuple(t for t in o.trees if t <= args.trees) or (args.trees,)
        kw["base_trees"] = min(o.base_trees, args.trees)
    if args.gains is not None:
        kw["gains"] = args.gains
    return training.Options(**{**o.__dict__, **kw}).validate()


def _cut_all(sessions: Sequence[se.Session], args: argparse.Namespace) -> list[se.Session]:
    from host import cuts
    out = list(sessions)
    for text in args.cut or []:
        c = _parse_cut(cuts, text)
        out = [cuts.keep(s, c) for s in out]
    for text in args.drop or []:
        c = _parse_cut(cuts, text)
        out = [cuts.drop(s, c) for s in out]
    return out


def _parse_cut(cuts: Any, text: str) -> Any:
    try:
        return cuts.parse(text)
    except ValueError as e:
        raise Refused(str(e)) from None


def run_train(sessions: Sequence[se.Session], args: argparse.Namespace
              ) -> tuple[Any, dict[str, Any]]:
    """Everything `train` computes, nothing written (the benchmark times this)."""
    from host import training
    t0 = time.perf_counter()
    limits = _limits(args)
    modes = {s.rec.emg_mode for s in sessions}
    if len(modes) != 1:
        raise Refused(f"cannot train on a mix of EMG modes {sorted(modes)}")
    tr = training.train(sessions, limits, _options(args, modes.pop()), scheme=args.labelling,
                        l_open=_permille(args.l_open, "--l-open"),
                        l_close=_permille(args.l_close, "--l-close"), progress=_progress(args))
    from codegen.export import forest_stats
    forest = forest_stats(tr.model)
    model_id = _model_id(sessions, tr)
    rep = training_report(sessions, tr, args.profile, model_id, forest,
                          time.perf_counter() - t0)
    return tr, rep


def cmd_train(args: argparse.Namespace) -> int:
    sessions = _cut_all(_load_all(args.sessions, None, _progress(args)), args)
    tr, rep = run_train(sessions, args)
    rp = _rp()
    th_ = rep["thresholds"]
    sp = rep["features"]
    _say(f"trained {rep['model_id']}: {rep['forest']['n_estimators']} trees, depth "
         f"{rep['forest']['max_depth']}, {rep['forest']['n_nodes']} nodes on "
         f"{rep['frames']['labelled']} frames; features {sp['kind']} window "
         f"{sp.get('window')} step {sp.get('step')} ({len(rep['search'])} settings "
         "cross-validated)")
    _say(f"L_O = {th_['l_open']:.3f} ({th_['l_open_source']}), L_C = {th_['l_close']:.3f} "
         f"({th_['l_close_source']}): cross-validated {th_['chosen']['correct']}/"
         f"{th_['chosen']['events']} correct events, {th_['chosen']['sustained_spurious']} "
         "spurious during sustained intent")
    if th_["warning"]:
        _err_plain(f"orthosis: warning: {th_['warning']}")
    from codegen.errors import CodegenError
    from codegen.export import export_forest
    X = np.concatenate([s.X[s.labelled] for s in tr.streams])
    y = np.concatenate([s.labels[s.labelled] for s in tr.streams]).astype(np.int64)
    with staged_dir(Path(args.out), args.force) as tmp:
        try:
            pkg = export_forest(tr.model, tmp / "package", model_id=rep["model_id"],
                                profile=args.profile, train_data=(X, y),
                                extra_manifest=trained_extra(
                                sessions[0].rec.emg_mode, tr, {
                                    "sessions": [s["name"] for s in rep["sessions"]],
                                    "profile": rep["profile"], "seed": rep["seed"],
                                    "labelling": sorted({s["labelling"]
                                                         for s in rep["sessions"]}),
                                }))
        except CodegenError as e:
            raise Refused(f"the model package cannot be built for {args.profile}: {e}") from None
        rep["package"] = {"backend": pkg.backend,
                          "files": {k: v["bytes"] for k, v in pkg.manifest["files"].items()}}
        traces = []
        for k, (s, fr) in enumerate(zip(sessions, tr.streams, strict=True), start=1):
            tc = tr.cv_trace(k - 1)
            m = ev.score(tc["command"], tc["labels"], tc["t_s"])
            png = f"cv-{k}.png"
            rp.trace_figure(tmp / png, t_s=tc["t_s"], labels=tc["labels"],
                            command=tc["command"], p_open2=tc["p_open2"], emg_t=s.rec.t_s,
                            emg=s.rec.emg, events=m["events"], l_open=tr.l_open,
                            l_close=tr.l_close,
                            title=f"{s.name}: cross-validated (held-out cycles), "
                                  f"L_O={tr.l_open / 1000:.2f} L_C={tr.l_close / 1000:.2f}")
            traces.append({"name": fr.name, "figure": png, "metrics": m})
        rep["cv_traces"] = traces
        rp.grid_figure(tmp / "grid.png", th_["grid"], th_["chosen"])
        (tmp / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
        (tmp / "report.md").write_text(rp.training_markdown(rep))
    _say(f"wrote {args.out}/ (package/, report.md, report.json, grid.png, cv-*.png)")
    return EXIT_OK


# ---------------------------------------------------------------------------- evaluate


def _save_trace(path: Path, e: ev.Evaluation) -> None:
    np.savez_compressed(
        path, t_s=e.frames.t_s, labels=e.frames.labels, command=e.run.command,
        p_open=e.run.p_open, p_open2=e.run.p_open2, emg_t=e.session.rec.t_s,
        emg=e.session.rec.emg.astype(np.int32), l_open=e.l_open, l_close=e.l_close)


def _line(m: dict[str, Any]) -> str:
    lat = m["median_latency_s"]
    return (f"accuracy {100 * m['accuracy']:.1f} %, correct events "
            f"{m['n_correct']}/{m['n_events']}, median latency "
            f"{'n/a' if lat is None else f'{1000 * lat:.0f} ms'}, spurious "
            f"{m['spurious_changes_per_min']:.2f}/min")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from host import donning as dn
    from host import metrics
    pkg = ev.load_package(args.model)
    sessions = _cut_all(_load_all(args.sessions, None, _progress(args)), args)
    lo = _permille(args.l_open, "--l-open")
    lc = _permille(args.l_close, "--l-close")
    cmap = None
    if args.calibration is not None:
        if pkg.reference is None:
            raise Refused(f"{args.model}: the package has no donning reference to calibrate "
                          "against (trained before issue 10, or with the paper's features)")
        cal = se.load_any(args.calibration)
        opts = pkg.manifest.get("donning") or {}
        cmap = dn.calibrate(pkg.reference, cal, opts.get("gains", "channel"),
                            opts.get("rotate", True))
    results = [ev.evaluate(pkg, s, l_open=lo, l_close=lc, scheme=args.labelling, cmap=cmap,
                           progress=_progress(args)) for s in sessions]
    names = _unique([r.session.name for r in results])
    out_json = []
    say = _err_plain if args.json else _say  # --json: stdout carries only the JSON
    if cmap is not None:
        say(f"donning calibration from {args.calibration}: shift {cmap.shift}, gains "
            f"{list(cmap.gains)} (1/256)")
    for name, r in zip(names, results, strict=True):
        m = r.metrics
        say(f"{name}: {_line(m)} "
            f"(L_O={r.l_open / 1000:.2f} L_C={r.l_close / 1000:.2f}, {r.frames.scheme})")
        (cc, co), (oc, oo) = m["confusion"]
        say(f"  confusion (frames, label -> command): close->close {cc}, close->open {co}, "
            f"open->close {oc}, open->open {oo}")
        j = r.to_json()
        j["name"] = name
        out_json.append(j)
    pooled = metrics.pooled([r.metrics for r in results])
    say(f"pooled over {len(results)} file(s): {_line(pooled)}")
    if args.out is not None:
        with staged_dir(Path(args.out), args.force) as tmp:
            for name, r, j in zip(names, results, out_json, strict=True):
                d = tmp / name
                d.mkdir()
                (d / "evaluation.json").write_text(json.dumps(j, indent=1) + "\n")
                _save_trace(d / "trace.npz", r)
            (tmp / "pooled.json").write_text(json.dumps(pooled, indent=1) + "\n")
        say(f"wrote {args.out}/ ({len(results)} evaluation(s), pooled.json)")
    if args.json:
        print(json.dumps({"evaluations": out_json, "pooled": pooled}, indent=1))
    return EXIT_OK


# ------------------------------------------------------------------------------ report


def _find_evaluations(paths: Sequence[Path]) -> list[Path]:
    found: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_file() and p.name == "evaluation.json":
            found.append(p.parent)
        elif (p / "evaluation.json").is_file():
            found.append(p)
        elif p.is_dir():
            found += sorted(q.parent for q in p.rglob("evaluation.json"))
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    if not found:
        raise FileNotFoundError(f"no evaluation.json under {', '.join(map(str, paths))} "
                                "(run `orthosis evaluate ... --out DIR` first)")
    return found


def _read_evaluation(d: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    f = d / "evaluation.json"
    try:
        j = json.loads(f.read_text())
        tr = np.load(d / "trace.npz")
        return j, {k: tr[k] for k in tr.files}
    except (ValueError, OSError, KeyError) as e:
        raise RecordingError(f, 1, f"unreadable evaluation: {e}") from None


def cmd_report(args: argparse.Namespace) -> int:
    from tqdm import tqdm
    rp = _rp()
    dirs = _find_evaluations(args.evaluations)
    loaded = [_read_evaluation(d) for d in dirs]
    names = _unique([j.get("name", d.name) for (j, _), d in zip(loaded, dirs, strict=True)])
    with staged_dir(Path(args.out), args.force) as tmp:
        lines = ["# Evaluation report", "", "## Table II (this run)", "",
                 rp.table2([j for j, _ in loaded]), ""]
        for name, (j, tr) in tqdm(list(zip(names, loaded, strict=True)), desc="figures",
                                  unit="fig", leave=False,
                                  disable=_disable(_progress(args), loaded)):
            png = f"{name}.png"
            rp.trace_figure(tmp / png, t_s=tr["t_s"], labels=tr["labels"],
                            command=tr["command"], p_open2=tr["p_open2"], emg_t=tr["emg_t"],
                            emg=tr["emg"], events=j["metrics"].get("events", []),
                            l_open=int(tr["l_open"]), l_close=int(tr["l_close"]),
                            title=f"{name} (subject {j.get('subject')}, model "
                                  f"{j.get('model_id')}, {j.get('labelling')})")
            conf = f"{name}-confusion.png"
            rp.confusion_figure(tmp / conf, j["metrics"]["confusion"],
                                title=f"{name}: frames by label and command")
            lines += [f"## {name}", "", f"model {j.get('model_id')}, L_O={j['l_open']:.2f}, "
                      f"L_C={j['l_close']:.2f}, labelling {j.get('labelling')}", "",
                      rp.metrics_markdown(j["metrics"]), f"![{name}]({png})",
                      f"![{name} confusion]({conf})", ""]
        (tmp / "table2.md").write_text(rp.table2([j for j, _ in loaded]))
        (tmp / "table2.csv").write_text(rp.table2_csv([j for j, _ in loaded]))
        (tmp / "report.md").write_text("\n".join(lines))
    _say(f"wrote {args.out}/ (report.md, table2.md, table2.csv, {len(loaded)} figure(s))")
    _say(rp.table2([j for j, _ in loaded]).rstrip())
    return EXIT_OK


# ------------------------------------------------------------------------------ example


def cmd_example(args: argparse.Namespace) -> int:
    src = Path(args.source)
    if not all((src / f"{g}.txt").is_file() for g in (0, 2, 7)):
        raise FileNotFoundError(f"{src}: not a myo-readings session folder (0.txt, 2.txt, 7.txt)")
    s = se.protocol_session(src, repeats=args.repeats, seed=args.seed)
    out = Path(args.out)
    try:
        se.write_session(out, s, overwrite=args.force)
    except FileExistsError:
        raise OutputError(f"{out}: already exists (use --force to replace it)") from None
    except OSError as e:
        raise OutputError(f"{out}: cannot write: {e}") from None
    _say(f"wrote {out}: {_describe(s)} (synthetic: real EMG, simulated device)")
    return EXIT_OK


# -------------------------------------------------------------------------------- main


def _threshold_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--l-open", type=float, metavar="L_O",
                   help=f"open threshold as a fraction 0..1 (e.g. 0.7); {what}")
    p.add_argument("--l-close", type=float, metavar="L_C",
                   help=f"close threshold as a fraction 0..1; {what}")


def _labelling_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labelling", choices=["auto", *lb.SCHEMES], default="auto",
                   help="auto: Table I when the session carries device state, plain "
                        "(open -> O, relax/close -> C) otherwise (default auto)")


def _cut_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cut", action="append", metavar="SPEC",
                   help="keep only this part of every session: A:B seconds, A%%:B%% of its "
                        "duration, or cycles:I-J (1-based); repeatable")
    p.add_argument("--drop", action="append", metavar="SPEC",
                   help="remove this part of every session (same forms; e.g. train with "
                        "--drop cycles:2, evaluate with --cut cycles:2)")


def parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    ap = argparse.ArgumentParser(
        prog="orthosis", formatter_class=fmt,
        description="Host training workbench for the EMG hand orthosis: import sessions, "
                    "train a model with thresholds, evaluate it, report figures and tables; "
                    "record, deploy and run a whole session with a device (`clinic`).",
        epilog="exit codes:" + EXIT_CODES)
    ap.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    ap.add_argument("-q", "--quiet", action="store_true",
                    help="no progress bars, no cue display")
    # the global options again on every subcommand (`orthosis train -q ...`); SUPPRESS: one
    # given before the subcommand is not reset by the subcommand's default
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress bars, no cue display")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "import", formatter_class=fmt, epilog="exit codes:" + EXIT_CODES, parents=[common],
        help="read and validate recordings; write them in the session format",
        description="Read recordings in any supported format (myo-readings session folders "
                    "or gesture files, a folder of such folders, ROAM-EMG/ChatEMG CSV, the "
                    "project's *.session.csv), validate them, and with --out write each as "
                    "OUT/<name>.session.csv (docs/session-format.md).")
    p.add_argument("sources", nargs="+", type=Path, metavar="SOURCE")
    p.add_argument("--out", type=Path, help="folder for the session files (default: only "
                                            "validate)")
    p.add_argument("--force", action="store_true", help="replace existing session files")
    for key, text in (("subject", "subject id"), ("arm", "arm (left/right)"),
                      ("armband_orientation", "how the armband sits"),
                      ("date", "recording date (ISO 8601)"),
                      ("firmware_version", "firmware version"),
                      ("model_version", "model version")):
        p.add_argument(f"--{key.replace('_', '-')}", dest=key, help=f"set metadata: {text}")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser(
        "train", formatter_class=fmt, epilog="exit codes:" + EXIT_CODES, parents=[common],
        help="label, train, choose thresholds, write model package and training report",
        description="Label the session(s) (Table I or plain), choose L_O and L_C by "
                    "cross-validation over the open/close cycles (unless given), fit a "
                    "seeded random forest within the board profile's size limits, and write "
                    "OUT/package/ (model.mpy, model.py, manifest.json with the thresholds), "
                    "OUT/report.md, report.json, grid.png and cv-*.png.")
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--profile", choices=sorted(profiles.PROFILES), default="esp32s3",
                   help="board profile whose forest limits apply (default esp32s3)")
    p.add_argument("--trees", type=int, help="fewer trees than the profile allows")
    p.add_argument("--depth", type=int, help="smaller depth than the profile allows")
    p.add_argument("--nodes", type=int, help="fewer nodes than the profile allows")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--folds", type=int, default=DEFAULT_FOLDS,
                   help=f"cross-validation folds over cycles (default {DEFAULT_FOLDS}; "
                        "capped at the number of cycles = leave-one-cycle-out)")
    p.add_argument("--features", choices=["td", "paper"], default="td",
                   help="td: time-domain features (MAV, WL, ZC, SSC; mode 0x01: values, sum, "
                        "WL), window and step cross-validated (default); paper: the paper's "
                        "envelope / values")
    p.add_argument("--window", type=int, help="pin the feature window (raw samples; mode "
                                              "0x01: frames) instead of cross-validating it")
    p.add_argument("--step", type=int, help="pin the feature step (raw samples, multiple "
                                            "of 4)")
    p.add_argument("--gains", choices=["channel", "global", "none"],
                   help="what the device's donning calibration normalises (default channel)")
    _threshold_args(p, "overrides the cross-validated choice")
    _labelling_arg(p)
    _cut_args(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate", formatter_class=fmt, epilog="exit codes:" + EXIT_CODES, parents=[common],
        help="run a trained model over other sessions and report the metrics",
        description="Run the model package (the generated model.py under the firmware's "
                    "own feature, filter and threshold code) over each session and print "
                    "accuracy, correct events (850 ms), latency, spurious changes per "
                    "minute and the confusion; with --out write OUT/<session>/"
                    "evaluation.json and trace.npz for `orthosis report`.")
    p.add_argument("model", type=Path, metavar="MODEL",
                   help="training output folder or its package/ folder")
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--json", action="store_true", help="also print the results as JSON")
    p.add_argument("--calibration", type=Path, metavar="SESSION",
                   help="a donning calibration recording (rest, open, close) of the sessions' "
                        "donning: the device's channel map is computed from it against the "
                        "package's reference and applied before the features")
    _threshold_args(p, "overrides the package's value")
    _labelling_arg(p)
    _cut_args(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "report", formatter_class=fmt, epilog="exit codes:" + EXIT_CODES, parents=[common],
        help="figures and a Table II for one or many evaluations",
        description="Read evaluation folders written by `orthosis evaluate --out` (or "
                    "folders holding them) and write OUT/report.md, one PNG per session "
                    "(ground truth, command, filtered p_open; 8 EMG channels with events) "
                    "and OUT/table2.md / table2.csv shaped like the paper's Table II.")
    p.add_argument("evaluations", nargs="+", type=Path, metavar="EVALUATION")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "example", formatter_class=fmt, epilog="exit codes:" + EXIT_CODES, parents=[common],
        help="write a synthetic protocol session (real EMG, simulated device) to try things",
        description="Build a session shaped like the paper's training protocol with the "
                    "device (relax/open/close x extended/retracting/retracted/extending, "
                    "about 22.5 s per repeat) from the real EMG of a myo-readings session "
                    "folder, with simulated device state, tendon position and force.")
    p.add_argument("source", type=Path, metavar="MYO_SESSION_FOLDER")
    p.add_argument("--out", type=Path, required=True, help="the .session.csv to write")
    p.add_argument("--repeats", type=int, default=2, help="protocol repeats (default 2: 45 s)")
    p.add_argument("--seed", type=int, default=0, help="force-noise seed (default 0)")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_example)

    from host import cli_device
    cli_device.add_commands(sub, fmt, "exit codes:" + EXIT_CODES, common)
    return ap


def version() -> str:
    from importlib import metadata

    try:
        return metadata.version("orthosis")
    except metadata.PackageNotFoundError:  # run from a source tree that was not installed
        return "0+unknown"


INPUT_ARGS = ("sources", "sessions", "model", "evaluations", "source", "session", "train",
              "test", "package")


def _refuse_output_over_input(args: argparse.Namespace) -> None:
    """--out that is an input, or a folder holding one, would be replaced by the output
    (with --force, deleted): refused before anything is read."""
    out = getattr(args, "out", None)
    if out is None:
        return
    out = Path(out).resolve()
    for name in INPUT_ARGS:
        value = getattr(args, name, None)
        for src in value if isinstance(value, list) else [value]:
            if not isinstance(src, Path):
                continue
            src = src.resolve()
            if src == out or out in src.parents:
                raise OutputError(f"--out {args.out} {'is' if src == out else 'holds'} the "
                                  f"input {src}: choose another output folder")


def _require_a_device(args: argparse.Namespace) -> None:
    """A device command with none of the ways to reach one (cli_device.device_args) is
    a usage error, exit 2, before anything is opened or read."""
    names = getattr(args, "device_from", None)
    if names and not any(getattr(args, n, None) for n in names):
        ways = [f"--{n}" for n in names]
        args.usage_error(f"give the device's --port (USB, e.g. /dev/ttyACM0) or "
                         f"{' or '.join(ways[1:])}")


# the commands whose --out is replaced only with --force: refused before any work (a
# training run takes minutes on a long session; it once ran to the end, then refused)
FORCE_TO_REPLACE = ("train", "evaluate", "report", "example")


def _refuse_existing_output(args: argparse.Namespace) -> None:
    out = getattr(args, "out", None)
    if args.command in FORCE_TO_REPLACE and out is not None and Path(out).exists() \
            and not args.force:
        raise OutputError(f"{out}: already exists (use --force to replace it)")


def main(argv: Sequence[str] | None = None) -> int:
    from host.devlink import LinkError, Unreachable
    from host.devlink import Refused as DeviceRefused
    from host.flash import FlashError
    from host.package import PackageError
    from host.protocol import Stopped

    ap = parser()
    try:
        args = ap.parse_args(argv)
        _require_a_device(args)
    except SystemExit as e:  # --help, --version (0) or a usage error (2)
        return int(e.code or 0)
    if not hasattr(args, "quiet"):
        args.quiet = False
    # -q: no notes from the modules it runs either (which interpreter a budget is taken in)
    logging.getLogger("orthosis").setLevel(logging.ERROR if args.quiet else logging.NOTSET)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        _refuse_output_over_input(args)
        _refuse_existing_output(args)
        return func(args)
    except RecordingError as e:
        _err(str(e))
        return EXIT_INPUT
    except FileNotFoundError as e:
        _err(str(e))
        return EXIT_INPUT
    except Refused as e:
        _err(f"refused: {e}")
        return EXIT_REFUSED
    except (OutputError, FileExistsError, PermissionError) as e:
        _err(str(e))
        return EXIT_OUTPUT
    except (Unreachable, TimeoutError) as e:  # no device, or it went away
        _err(f"device: {e}; nothing written")
        return EXIT_DEVICE
    except DeviceRefused as e:
        hint = {3: " (wrong key file? give the clinic's --key-file, or `orthosis "
                   "provision` a new device)", 7: " (run `orthosis provision` first)",
                6: " (check `orthosis status`: a fault, or no model for EMG control)"}
        _err(f"device: {e}{hint.get(e.reason, '')}; nothing written")
        return EXIT_REFUSED
    except LinkError as e:  # the device cannot do it: the message says what would
        _err(f"device: {e}")
        return EXIT_REFUSED
    except (FlashError, PackageError) as e:  # an unsafe or unsigned package, an install cut
        _err(str(e))
        return EXIT_REFUSED
    except (KeyboardInterrupt, Stopped):
        _err("interrupted; nothing written")
        return EXIT_INTERRUPTED
    except Exception:
        traceback.print_exc()
        _err("internal error (the traceback above); nothing written")
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
