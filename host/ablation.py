"""One table from several ``host.evidence`` runs (each with one part of this project's
pipeline replaced): what each part contributes, cross-session and within-session.

    python -m host.ablation build/evidence build/ablation/envelope build/ablation/no-rotate ...

Each argument is an evidence output folder (its ``evidence.json``); the first column is
the folder's name and the options that differ from the first run's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def _cell(v: dict[str, Any] | None) -> str:
    if not v:
        return " | | "
    lat = v["median_latency_s"]
    return (f"{v['n_correct']}/{v['n_events']} | "
            f"{'n/a' if lat is None else f'{1000 * lat:.0f}'} | "
            f"{v['spurious_changes_per_min']:.2f}")


def table(runs: list[tuple[str, dict[str, Any]]], pipeline: str = "project") -> str:
    base = runs[0][1].get("options", {})
    parts = sorted({p for _, r in runs for k in r["summary"].get(pipeline, {}).values()
                    for p in k if p != "all"})
    head = ("| run | differs | cross events | latency (ms) | spurious/min | "
            + " | ".join(f"{p} cross" for p in parts)
            + " | within events | latency (ms) | spurious/min |")
    lines = [head, "|" + "---|" * (8 + len(parts))]
    for name, r in runs:
        o = r.get("options", {})
        diff = ", ".join(f"{k}={o[k]}" for k in sorted(o) if o.get(k) != base.get(k)) or "-"
        s = r["summary"].get(pipeline, {})
        c, w = s.get("cross", {}), s.get("within", {})
        per = " | ".join(f"{c[p]['n_correct']}/{c[p]['n_events']}, "
                         f"{c[p]['spurious_changes_per_min']:.2f}/min" if p in c else ""
                         for p in parts)
        lines.append(f"| {name} | {diff} | {_cell(c.get('all'))} | {per} | "
                     f"{_cell(w.get('all'))} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="host.evidence output folders")
    ap.add_argument("--pipeline", default="project")
    args = ap.parse_args(argv)
    runs = []
    for d in args.runs:
        f = d / "evidence.json" if d.is_dir() else d
        runs.append((d.name if d.is_dir() else d.stem, json.loads(f.read_text())))
    print(table(runs, args.pipeline), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
