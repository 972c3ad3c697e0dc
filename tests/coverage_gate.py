"""`make coverage`'s verdict: the branch coverage of every measured module, and the gate on
the safety and security modules (issue 14).

Reads coverage.py's JSON report (build/coverage/coverage.json) and prints one row per
module: statements, branches, branch coverage. A safety or security module (SAFETY) must
cover every branch, or name each missing one in docs/safety.md's table "Branches no unit
test takes" with its reason; for `core/app.py` only its fault paths (APP_FAULT_PATHS) are
held to that. Exit 1 when a missing branch is not named there, or a named one is covered
now (the table must say what is true). Branches are written as coverage.py prints them:
`from->to`, `to` a line or `exit`; a line as `line N`.

    python -m tests.coverage_gate [--json build/coverage/coverage.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "safety.md"
TABLE_TITLE = "Branches no unit test takes"

# what decides motion, force, faults, authentication and package loading (issue 14, with
# what issues 9 and 11 added: release, homing, clock, schema, atomic writes, the service)
SAFETY = [
    "firmware/core/safety.py", "firmware/core/release.py", "firmware/core/homing.py",
    "firmware/core/tendon.py", "firmware/core/pid.py", "firmware/core/intent.py",
    "firmware/core/faults.py", "firmware/core/clock.py", "firmware/core/link.py",
    "firmware/core/auth.py", "firmware/core/frames.py", "firmware/core/modelpkg.py",
    "firmware/core/schema.py", "firmware/core/config.py", "firmware/core/atomic.py",
    "firmware/core/service.py",
]
APP = "firmware/core/app.py"
APP_FAULT_PATHS = [
    "App.step", "App._decide", "App._release", "App._open_clutch", "App._set_clutch",
    "App._faults_changed", "App._led", "App.fail", "App.run", "App._home",
    "App._read_loadcell", "App._load_model", "App._drop_model", "App._allows",
]


def _arc(a: list[int]) -> str:
    return f"{a[0]}->{'exit' if a[1] < 0 else a[1]}"


def documented(text: str) -> dict[tuple[str, str], str]:
    """(module, branch) -> reason, from the table under TABLE_TITLE in docs/safety.md."""
    out: dict[tuple[str, str], str] = {}
    i = text.find(TABLE_TITLE)
    if i < 0:
        return out
    for line in text[i:].splitlines()[1:]:
        if line.startswith("#"):
            break
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if len(cells) == 3 and cells[0].startswith("`"):
            for branch in cells[1].replace("`", "").split(","):
                out[(cells[0].strip("`"), branch.strip())] = cells[2]
    return out


def _missing(region: dict) -> list[str]:
    """Missing branches, then each run of statements no test ran that no missing branch
    leads into (the body of a function never called), as `line N` or `lines N-M`."""
    arcs = [_arc(a) for a in region["missing_branches"]]
    targets = {a[1] for a in region["missing_branches"]}
    missing = set(region["missing_lines"])
    runs: list[list[int]] = []
    prev_missing = False
    for n in sorted(missing | set(region["executed_lines"])):
        if n in missing:
            if prev_missing:
                runs[-1].append(n)
            else:
                runs.append([n])
        prev_missing = n in missing
    for run in runs:
        if run[0] not in targets:
            arcs.append(f"line {run[0]}" if len(run) == 1 else f"lines {run[0]}-{run[-1]}")
    return arcs


def missing_branches(report: dict) -> dict[str, list[str]]:
    """Per safety module (app: its fault paths), the branches no test took."""
    files = report["files"]
    out: dict[str, list[str]] = {}
    for path in SAFETY:
        f = files.get(path)
        out[path] = ["never run"] if f is None else _missing(f)
    f = files.get(APP)
    if f is None:
        out[APP] = ["never run"]
    else:
        arcs = []
        for fn in APP_FAULT_PATHS:
            region = f["functions"].get(fn)
            if region is None:
                arcs.append(f"no function {fn}")
            else:
                arcs += _missing(region)
        out[APP] = arcs
    return out


def table(report: dict) -> list[str]:
    rows = [f"{'module':28} {'stmts':>6} {'miss':>6} {'branches':>8} {'partial':>7}  "
            "branch cover"]
    for path, f in sorted(report["files"].items()):
        s = f["summary"]
        nb = s["num_branches"]
        cover = 100.0 * s["covered_branches"] / nb if nb else 100.0
        mark = " *" if path in SAFETY or path == APP else ""
        name = path.replace("firmware/", "")
        rows.append(f"{name:28} {s['num_statements']:6d} {s['missing_lines']:6d} {nb:8d} "
                    f"{s['num_partial_branches']:7d}  {cover:6.1f} %{mark}")
    f = report["files"].get(APP)
    if f is not None:
        nb = cov = 0
        for fn in APP_FAULT_PATHS:
            r = f["functions"].get(fn)
            if r is not None:
                nb += r["summary"]["num_branches"]
                cov += r["summary"]["covered_branches"]
        pct = 100.0 * cov / nb if nb else 100.0
        rows.append(f"{'core/app.py (fault paths)':28} {'':6} {'':6} {nb:8d} {'':7}  "
                    f"{pct:6.1f} % *")
    rows.append("* safety or security module: every branch taken, or named in docs/safety.md")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=ROOT / "build" / "coverage" / "coverage.json")
    args = ap.parse_args(argv)
    report = json.loads(args.json.read_text())
    print("\n".join(table(report)))
    named = documented(DOC.read_text())
    bad = 0
    missing = missing_branches(report)
    for path, arcs in missing.items():
        short = path.replace("firmware/", "")
        for arc in arcs:
            if (short, arc) in named:
                print(f"justified  {short} {arc}: {named[(short, arc)]}")
            else:
                print(f"MISSING    {short} {arc}: no test takes it, docs/safety.md does not "
                      "say why")
                bad += 1
    for (short, arc) in named:
        if arc not in missing.get("firmware/" + short, []):
            print(f"STALE      {short} {arc}: named in docs/safety.md but covered (or gone)")
            bad += 1
    print("coverage gate: " + ("ok" if not bad else f"{bad} branch(es) to test or justify"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
