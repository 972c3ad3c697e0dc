"""Figures and tables like the paper's results (Section V), and the training report.

* :func:`trace_figure`: the paper's result figure. Top: ground truth (solid red), the
  command (dotted blue) and the filtered p_open before thresholding (solid orange), with
  the two thresholds; bottom: the 8 EMG channels with the ground-truth events marked
  (green: to open, grey: to close; a tick on top for each event judged correct, a cross
  for each missed one).
* :func:`table2`: a table shaped like the paper's Table II (per subject, % accuracy and
  correct events without and with the device).
* :func:`grid_figure`, :func:`training_markdown`: how the cross-validated score moved over
  the threshold grid and what was chosen.
* :func:`confusion_figure`: frames by label and command; :func:`force_figure`: tendon
  force and position against time with the cues (the paper's Fig. 6).

Matplotlib runs on the Agg backend (files only, no display).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from host import labels as lb  # noqa: E402

Q = 1000
MAX_POINTS = 20_000  # per EMG channel before the plot shows min/max per bucket


def _envelope(t: np.ndarray, y: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = int(np.ceil(len(t) / n))
    m = len(t) // k * k
    tt = t[:m].reshape(-1, k)[:, 0]
    yy = y[:m].reshape(-1, k)
    return tt, yy.min(axis=1), yy.max(axis=1)


EVENT_OK = dict(marker="v", color="tab:green", ms=6, ls="none")
EVENT_BAD = dict(marker="x", color="black", ms=6, ls="none", mew=1.5)
LEGEND = dict(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
              borderaxespad=0.0)


def _event_handles(events: Sequence[dict[str, Any]]) -> list[Any]:
    """Legend entries for the event row and the event lines (every marker explained)."""
    from matplotlib.lines import Line2D

    return [Line2D([], [], **EVENT_OK, label="event correct (command follows\n"
                                            "within 850 ms and holds)"),
            Line2D([], [], **EVENT_BAD, label="event not correct (missed,\n"
                                              "late or not held)"),
            Line2D([], [], color="tab:green", lw=0.8, label="ground truth changes to open"),
            Line2D([], [], color="tab:gray", lw=0.8, label="ground truth changes to close")]


def trace_figure(path: Path, *, t_s: np.ndarray, labels: np.ndarray, command: np.ndarray,
                 p_open2: np.ndarray, emg_t: np.ndarray, emg: np.ndarray,
                 events: Sequence[dict[str, Any]] = (), l_open: int | None = None,
                 l_close: int | None = None, title: str = "",
                 emg_unit: str = "raw, int8 ADC counts") -> Path:
    """Write the two-panel result figure as PNG (module docstring). ``labels`` may hold
    -1 (unlabelled): those frames leave a gap in the ground-truth line. Legends sit beside
    the panels, never over the data; the EMG panel has a scale bar in its unit."""
    gt = np.where(np.asarray(labels) == lb.UNLABELLED, np.nan, labels).astype(float)
    fig, (top, bot) = plt.subplots(2, 1, figsize=(13, 6.8), sharex=True,
                                   gridspec_kw={"height_ratios": [1, 1.3]})
    top.plot(t_s, gt, "-", color="tab:red", lw=1.8, label="ground truth (1 = open)")
    top.plot(t_s, np.asarray(command, dtype=float), ":", color="tab:blue", lw=1.8,
             label="command (1 = open)")
    top.plot(t_s, np.asarray(p_open2) / (2 * Q), "-", color="tab:orange", lw=1.0,
             label="p_open, median over 0.5 s")
    if l_open is not None:
        top.axhline(l_open / Q, color="tab:orange", ls="--", lw=0.8,
                    label=f"L_O = {l_open / Q:.2f} (open at or above)")
    if l_close is not None:
        top.axhline(1 - l_close / Q, color="tab:gray", ls="--", lw=0.8,
                    label=f"1 - L_C = {1 - l_close / Q:.2f} (close at or below)")
    for ev in events:
        top.plot(ev["t_s"], 1.1, **(EVENT_OK if ev.get("correct") else EVENT_BAD))
    top.set_ylim(-0.08, 1.18)
    top.set_yticks([0, 0.5, 1], ["0 close", "0.5", "1 open"])
    top.set_ylabel("intent, command, p_open")
    handles, names = top.get_legend_handles_labels()
    extra = _event_handles(events) if len(events) else []
    top.legend(handles + extra, names + [h.get_label() for h in extra], **LEGEND)
    if title:
        top.set_title(title, fontsize=10, loc="left")

    e = np.asarray(emg, dtype=float)
    span = float(np.percentile(np.abs(e), 99.5)) * 2 if e.size else 1.0
    span = span or 1.0
    n_ch = e.shape[1] if e.ndim == 2 else 0
    for c in range(n_ch):
        off = (n_ch - 1 - c) * span
        if len(emg_t) > MAX_POINTS:
            tt, lo, hi = _envelope(np.asarray(emg_t), e[:, c], MAX_POINTS)
            bot.fill_between(tt, lo + off, hi + off, lw=0, color=f"C{c}")
        else:
            bot.plot(emg_t, e[:, c] + off, lw=0.4, color=f"C{c}")
    bot.set_yticks([(n_ch - 1 - c) * span for c in range(n_ch)],
                   [f"ch{c + 1}" for c in range(n_ch)])
    for ev in events:
        colour = "tab:green" if ev.get("label") == "open" else "tab:gray"
        for ax in (top, bot):
            ax.axvline(ev["t_s"], color=colour, lw=0.7, alpha=0.7)
    if n_ch:  # a scale bar: how tall one unit of signal is, in the data's own unit
        bar = float(f"{span / 2:.1g}")
        x = float(np.asarray(emg_t)[-1]) if len(emg_t) else 0.0
        bot.plot([x, x], [-span / 2, -span / 2 + bar], color="black", lw=2.5,
                 clip_on=False, transform=bot.transData)
        bot.annotate(f"{bar:g}", (x, -span / 2 + bar / 2), xytext=(6, 0),
                     textcoords="offset points", va="center", fontsize=8)
        from matplotlib.lines import Line2D

        bot.legend([Line2D([], [], color="black", lw=2.5)],
                   [f"scale bar: {bar:g}\n({emg_unit})"], **LEGEND)
    bot.set_xlabel("time (s)")
    bot.set_ylabel(f"EMG, channels stacked\n({emg_unit})")
    fig.tight_layout()
    fig.subplots_adjust(right=0.78)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def grid_figure(path: Path, points: Sequence[dict[str, Any]], chosen: dict[str, Any],
                title: str = "") -> Path:
    """Cross-validated correct events over (L_O, L_C), one colour per count; pairs with a
    spurious change during sustained intent marked x; pairs not searched (L_O + L_C < 1,
    where both would fire and CLOSE wins) left white and said so; the chosen pair
    circled."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    los = sorted({p["l_open"] for p in points})
    lcs = sorted({p["l_close"] for p in points})
    grid = np.full((len(los), len(lcs)), np.nan)
    bad = np.zeros_like(grid, dtype=bool)
    n_events = max((int(p["events"]) for p in points), default=0)
    for p in points:
        i, j = los.index(p["l_open"]), lcs.index(p["l_close"])
        grid[i, j] = p["correct"]
        bad[i, j] = p["sustained_spurious"] > 0
    top = max(1, n_events)
    cmap = ListedColormap(plt.get_cmap("viridis")(np.linspace(0, 1, top + 1)))
    norm = BoundaryNorm(np.arange(-0.5, top + 1.5), cmap.N)
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(lcs) + 4.5),
                                    max(3.5, 0.4 * len(los) + 1.8)))
    im = ax.imshow(grid, origin="lower", cmap=cmap, norm=norm, aspect="auto")
    for i, j in zip(*np.nonzero(bad), strict=True):
        ax.text(j, i, "x", ha="center", va="center", color="white", fontsize=8)
    ax.plot(lcs.index(chosen["l_close"]), los.index(chosen["l_open"]), "o", mfc="none",
            mec="red", ms=14, mew=2)
    ax.set_xticks(range(len(lcs)), [f"{v:.2f}" for v in lcs], rotation=90, fontsize=7)
    ax.set_yticks(range(len(los)), [f"{v:.2f}" for v in los], fontsize=7)
    ax.set_xlabel("L_C (close when the median p_close reaches it)")
    ax.set_ylabel("L_O (open when the median p_open reaches it)")
    cb = fig.colorbar(im, ax=ax, ticks=range(top + 1), fraction=0.05, pad=0.02)
    cb.set_label(f"correct events of {n_events} (cross-validated)")
    ax.legend([Line2D([], [], marker="o", mfc="none", mec="red", ms=10, mew=2, ls="none"),
               Line2D([], [], marker="$x$", color="black", ms=7, ls="none"),
               Patch(facecolor="white", edgecolor="0.6")],
              ["chosen pair", "a spurious change during\nsustained intent",
               "not searched: L_O + L_C < 1\n(both fire; CLOSE wins)"],
              loc="upper left", bbox_to_anchor=(1.25, 1.0), fontsize=8, frameon=False)
    ax.set_title(title or "threshold grid", fontsize=9, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def confusion_figure(path: Path, confusion: Sequence[Sequence[int]], title: str = "") -> Path:
    """The 2x2 frame confusion (rows: label, columns: command) as counts and row shares."""
    m = np.asarray(confusion, dtype=float)
    share = m / np.maximum(1, m.sum(axis=1, keepdims=True))
    fig, ax = plt.subplots(figsize=(4.6, 3.8))
    im = ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for i in range(2):
        for j in range(2):
            ax.text(j, i, f"{int(m[i, j])} frames\n{100 * share[i, j]:.0f} %", ha="center",
                    va="center", color="white" if share[i, j] > 0.6 else "black", fontsize=9)
    ax.set_xticks([0, 1], ["close", "open"])
    ax.set_yticks([0, 1], ["close", "open"])
    ax.set_xlabel("command (what the device did)")
    ax.set_ylabel("label (what was meant)")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="share of the label's frames")
    ax.set_title(title or "confusion (frames)", fontsize=9, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def force_figure(path: Path, *, t_s: np.ndarray, force_n: np.ndarray, x_mm: np.ndarray,
                 phases: Sequence[tuple[float, float, str]] = (), soft_n: float | None = None,
                 hard_n: float | None = None, title: str = "") -> Path:
    """Tendon force and position against time (the paper's Fig. 6), with the cue phases
    shaded: what the orthosis did to the hand during a pick and place."""
    from matplotlib.patches import Patch

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(13, 5.2), sharex=True,
                                  gridspec_kw={"height_ratios": [1.3, 1]})
    shade = {"open": "#c8e6c9", "close": "#ffcdd2", "relax": "#eceff1"}
    for a in (ax, ax2):
        for t0, t1, cue in phases:
            a.axvspan(t0, t1, color=shade.get(cue, "white"), lw=0)
    ax.plot(t_s, force_n, color="tab:red", lw=1.0, label="tendon force")
    if soft_n is not None:
        ax.axhline(soft_n, color="tab:orange", ls="--", lw=0.8,
                   label=f"soft limit {soft_n:g} N (no further retraction)")
    if hard_n is not None:
        ax.axhline(hard_n, color="black", ls="--", lw=0.8,
                   label=f"hard limit {hard_n:g} N (safe state)")
    ax.set_ylabel("force (N)")
    ax2.plot(t_s, x_mm, color="tab:blue", lw=1.0, label="tendon position")
    ax2.set_ylabel("retraction (mm)")
    ax2.set_xlabel("time (s)")
    cues = [Patch(color=shade[c], label=f"cue: {c}") for c in ("open", "close", "relax")
            if any(p[2] == c for p in phases)]
    h, n = ax.get_legend_handles_labels()
    ax.legend(h + cues, n + [c.get_label() for c in cues], **LEGEND)
    ax2.legend(**LEGEND)
    if title:
        ax.set_title(title, fontsize=10, loc="left")
    fig.tight_layout()
    fig.subplots_adjust(right=0.78)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


# ------------------------------------------------------------------------------ tables


def _pct(x: float | None) -> str:
    return "N/A" if x is None else f"{100 * x:.1f}%"


def table2_rows(evaluations: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per subject, without and with the device: accuracy over all frames of that
    subject's sessions in that condition, and correct / total events summed."""
    acc: dict[tuple[str, bool], list[float]] = {}
    for ev in evaluations:
        m = ev["metrics"]
        key = (str(ev.get("subject", "?")), bool(ev.get("with_device")))
        a = acc.setdefault(key, [0.0, 0.0, 0.0, 0.0, 0.0])
        a[0] += m["accuracy"] * m["n_frames"]
        a[1] += m["n_frames"]
        a[2] += m["n_correct"]
        a[3] += m["n_events"]
        a[4] += 1
    rows = []
    for subject in sorted({k[0] for k in acc}):
        row: dict[str, Any] = {"subject": subject}
        for dev, tag in ((False, "without"), (True, "with")):
            got = acc.get((subject, dev))
            row[f"{tag}_accuracy"] = got[0] / got[1] if got and got[1] else None
            row[f"{tag}_correct"] = int(got[2]) if got else None
            row[f"{tag}_events"] = int(got[3]) if got else None
            row[f"{tag}_sessions"] = int(got[4]) if got else 0
        rows.append(row)
    return rows


def _events(row: dict[str, Any], tag: str) -> str:
    c, n = row[f"{tag}_correct"], row[f"{tag}_events"]
    return "N/A" if c is None else f"{c}/{n}"


def table2(evaluations: Sequence[dict[str, Any]]) -> str:
    """Markdown table shaped like the paper's Table II."""
    rows = table2_rows(evaluations)
    out = [
        "| Subject | Without device: % Accuracy | Correct Events "
        "| With device: % Accuracy | Correct Events |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(f"| {r['subject']} | {_pct(r['without_accuracy'])} | {_events(r, 'without')} "
                   f"| {_pct(r['with_accuracy'])} | {_events(r, 'with')} |")
    return "\n".join(out) + "\n"


def table2_csv(evaluations: Sequence[dict[str, Any]]) -> str:
    rows = table2_rows(evaluations)
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


def metrics_markdown(m: dict[str, Any]) -> str:
    lat = m.get("median_latency_s")
    conf = m["confusion"]
    lines = [
        f"- accuracy: {100 * m['accuracy']:.1f} % of {m['n_frames']} labelled frames"
        + (f" ({m['n_unlabelled_frames']} unlabelled left out)"
           if m.get("n_unlabelled_frames") else ""),
        f"- correct events (850 ms): {m['n_correct']}/{m['n_events']}",
        f"- median latency: {'n/a' if lat is None else f'{1000 * lat:.0f} ms'}",
        f"- spurious command changes: {m['spurious_changes_per_min']:.2f}/min "
        f"({m['n_spurious_changes']}); during sustained intent "
        f"{m['sustained_spurious_per_min']:.2f}/min ({m['n_sustained_spurious']})",
        "- confusion (frames; rows label, columns command):",
        "",
        "  | label \\ command | close | open |",
        "  |---|---|---|",
        f"  | close | {conf[0][0]} | {conf[0][1]} |",
        f"  | open | {conf[1][0]} | {conf[1][1]} |",
    ]
    events = m.get("events") or []
    if events:
        lines += ["", "  | event t (s) | to | correct | latency (ms) | reason |",
                  "  |---|---|---|---|---|"]
        for e in events:
            la = "" if e["latency_s"] is None else f"{1000 * e['latency_s']:.0f}"
            lines.append(f"  | {e['t_s']:.2f} | {e['label']} | {'yes' if e['correct'] else 'no'}"
                         f" | {la} | {e['reason']} |")
    return "\n".join(lines) + "\n"


def grid_markdown(points: Sequence[dict[str, Any]]) -> str:
    """The grid as a table: rows L_O, columns L_C, cells ``correct/events`` with a ``*``
    where a spurious change happened during sustained intent."""
    los = sorted({p["l_open"] for p in points})
    lcs = sorted({p["l_close"] for p in points})
    cell = {(p["l_open"], p["l_close"]): p for p in points}
    out = ["| L_O \\ L_C | " + " | ".join(f"{v:.2f}" for v in lcs) + " |",
           "|---" * (len(lcs) + 1) + "|"]
    for lo in los:
        row = []
        for lc in lcs:
            p = cell.get((lo, lc))
            row.append("" if p is None else
                       f"{p['correct']}/{p['events']}{'*' if p['sustained_spurious'] else ''}")
        out.append(f"| {lo:.2f} | " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


def search_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """Every setting cross-validation tried (features, forest, median filter), with the
    figures of its best threshold pair."""
    out = ["| stage | features | window | step | trees | leaves | median (s) | L_O | L_C "
           "| correct/events | worst neighbour | sustained spurious | spurious | mean "
           "latency (ms) |", "|" + "---|" * 14]
    for r in rows:
        lat = r["mean_latency_s"]
        out.append(
            f"| {r['stage']} | {r['kind']} | {r['window']} | {r['step']} | {r['trees']} | "
            f"{r['leaves']} | {r['median_window_s']:.2f} | {r['l_open']:.2f} | "
            f"{r['l_close']:.2f} | {r['correct']}/{r['events']} | {r['robust_correct']} | "
            f"{r['sustained_spurious']} | {r['spurious']} | "
            f"{'n/a' if lat is None else f'{1000 * lat:.0f}'} |")
    return "\n".join(out) + "\n"


def training_markdown(rep: dict[str, Any]) -> str:
    th = rep["thresholds"]
    f = rep["forest"]
    sp = rep.get("features") or {}
    lines = [
        f"# Training report: {rep['model_id']}",
        "",
        f"- sessions: {', '.join(s['name'] for s in rep['sessions'])}",
        f"- labelling: {', '.join(sorted({s['labelling'] for s in rep['sessions']}))}",
        f"- frames: {rep['frames']['labelled']} labelled ({rep['frames']['open']} open, "
        f"{rep['frames']['close']} close), {rep['frames']['unlabelled']} unlabelled",
        f"- forest: {f['n_estimators']} trees, depth {f['max_depth']}, {f['n_nodes']} nodes "
        f"(profile {rep['profile']} limits {rep['limits']}), seed {rep['seed']}",
        f"- cross-validation: {rep['cv']['cycles']} open/close cycles in {rep['cv']['folds']} "
        "folds" + (f", each held-out cycle scored as recorded and as "
                   f"{rep['cv']['donnings']} simulated other donnings (the grid's events "
                   "count every one)" if rep["cv"].get("donnings") else ""),
        f"- features: {sp.get('kind', 'envelope')} ({sp.get('n_features', 8)} per frame), "
        f"window {sp.get('window', sp.get('envelope_window'))} samples, step "
        f"{sp.get('step', 4)}" + (f", deadband {sp['deadband']}" if "deadband" in sp else ""),
        "- donning calibration: "
        + ("reference figures in the package (the device maps a new donning to them)"
           if rep.get("donning_reference") else "none"),
        "",
    ]
    if th.get("warning"):
        lines += [f"**Warning:** {th['warning']}", ""]
    lines += [
        "## Thresholds",
        "",
        f"- **L_O = {th['l_open']:.3f}** ({th['l_open_source']}), "
        f"**L_C = {th['l_close']:.3f}** ({th['l_close_source']})",
        f"- why: {th['reason']}",
        f"- cross-validated at the chosen pair: {th['chosen']['correct']}/"
        f"{th['chosen']['events']} correct events, {th['chosen']['sustained_spurious']} "
        f"spurious changes during sustained intent, mean latency "
        + ("n/a" if th["chosen"]["mean_latency_s"] is None
           else f"{1000 * th['chosen']['mean_latency_s']:.0f} ms")
        + f", accuracy {100 * th['chosen']['accuracy']:.1f} %",
        "",
        "Score over the grid (correct/events; `*` = a spurious change during sustained "
        "intent):",
        "",
        grid_markdown(th["grid"]),
    ]
    if rep.get("search"):
        lines += ["## Settings cross-validated", "",
                  "Features with a base forest, then forest sizes, then the median filter "
                  "(host/training.py); the chosen one is the best of the last stage.", "",
                  search_markdown(rep["search"])]
    if rep.get("cv_metrics"):
        lines += ["## Cross-validated trace at the chosen thresholds", "",
                  metrics_markdown(rep["cv_metrics"]), "![cv](cv.png)", "", "![grid](grid.png)"]
    return "\n".join(lines) + "\n"
