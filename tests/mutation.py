"""`make mutation`: mutation testing (cosmic-ray) of the safety and security modules against
the fast unit tests under CPython (tests/quick.py), the score printed per module and every
surviving mutant listed in build/mutation/report.md.

    python -m tests.mutation [MODULE ...] [--fresh] [--report-only] [--recheck]

MODULE is a name of MODULES (default: all, smallest first). Each module's mutants run in a
copy of the work tree (build/mutation/tree: cosmic-ray edits the file in place, so a run
cut short never leaves a mutant in the real one), one after another under `nice`, each
against the case modules that watch it first (the first failing case kills it). Sessions
(build/mutation/MODULE.sqlite) resume where they stopped; --fresh starts them again.

A survivor is either killed by a new test or explained as equivalent in docs/mutation.md's
table (module, line, operator, the mutated line: the behaviour the mutant cannot
change). --recheck runs only the sessions' survivors again, against the tests as they are
now (after new cases were added to kill them), and records those killed now: minutes, not
a whole session; a fresh session (--fresh) is the full proof, and the one to give last. The score is
killed / (mutants - equivalent ones); a survivor not in the table, or a table row whose
mutant is now killed, is listed as such. Operators: cosmic-ray's, less those that only
restate another (EXCLUDE below).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "build" / "mutation"
TREE = OUT / "tree"
DOC = ROOT / "docs" / "mutation.md"
PY = sys.executable
ALL_CASES = ["control_law_cases", "link_cases", "control_cases", "safety_cases",
             "review9_cases", "app_cases", "app_fault_cases", "service_cases",
             "package_cases", "intent_cases", "frames_cases", "myo_cases", "hx711_cases",
             "alloc_cases", "forest_cases", "calibrate_cases", "safety_bounds_cases",
             "release_homing_cases", "schema_cases",
             "protocol_cases", "package_bounds_cases"]

# module: the case modules that watch it, first (the rest follow, in ALL_CASES order);
# smallest first, as `make mutation` runs them
MODULES = {
    "pid": ["control_law_cases", "control_cases"],
    "frames": ["link_cases", "frames_cases"],
    "auth": ["link_cases", "app_cases"],
    "tendon": ["control_law_cases", "control_cases"],
    "safety": ["safety_bounds_cases", "control_cases", "safety_cases", "review9_cases",
               "link_cases"],
    "faults": ["link_cases"],
    "clock": ["link_cases", "safety_cases"],
    "homing": ["release_homing_cases", "safety_cases"],
    "release": ["release_homing_cases", "safety_cases"],
    "intent": ["control_law_cases", "intent_cases"],
    "schema": ["schema_cases", "link_cases", "safety_cases"],
    "link": ["protocol_cases", "link_cases", "service_cases", "app_cases", "safety_cases"],
    "modelpkg": ["package_bounds_cases", "package_cases", "app_cases"],
}

# Replacing one arithmetic operator by each of eleven others restates the same mutant
# (a wrong operator) eleven times, most of them type errors on the device's integers: each
# is replaced by its nearest neighbours only. Comparisons turned into identity or
# membership tests (`a < b` -> `a is b`, `a in b`) are type errors or restate `==`.
_BINARY_KEPT = ("Add_Sub", "Add_Mul", "Sub_Add", "Sub_Mul", "Mul_Add", "Mul_FloorDiv",
                "Mul_Div", "Div_Mul", "FloorDiv_Mul", "FloorDiv_Div", "Mod_FloorDiv",
                "Pow_Mul", "LShift_RShift", "RShift_LShift", "BitAnd_BitOr", "BitOr_BitAnd",
                "BitXor_BitOr", "BitXor_BitAnd")
EXCLUDE = [
    "core/ReplaceBinaryOperator_(?!({})$)".format("|".join(_BINARY_KEPT)),
    "core/ReplaceComparisonOperator_(?!(Is|IsNot)_)[A-Za-z]+_(Is|IsNot|In|NotIn)$",
]


def module_path(name: str) -> str:
    return f"firmware/core/{name}.py"


def test_command(name: str) -> str:
    first = MODULES[name]
    cases = first + [c for c in ALL_CASES if c not in first]
    return "{} -m tests.quick {}".format(PY, " ".join(cases))


def copy_tree() -> None:
    """The work tree as it is (tracked and new files, not build/ or .venv) in TREE."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           check=True, capture_output=True, text=True).stdout.split("\n")
    if TREE.exists():
        shutil.rmtree(TREE)
    for f in files:
        src = ROOT / f
        if not f or not src.is_file() or f.startswith(("build/", ".venv/")):
            continue
        dst = TREE / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)


def config(name: str, timeout: float) -> Path:
    cfg = OUT / (f"{name}.toml")
    excl = ", ".join('"{}"'.format(e.replace("\\", "\\\\")) for e in EXCLUDE)
    cfg.write_text(
        "[cosmic-ray]\n"
        f'module-path = "{module_path(name)}"\n'
        f"timeout = {timeout:.1f}\n"
        "excluded-modules = []\n"
        f'test-command = "{test_command(name)}"\n\n'
        "[cosmic-ray.distributor]\n"
        'name = "local"\n\n'
        "[cosmic-ray.filters.operators-filter]\n"
        f"exclude-operators = [{excl}]\n")
    return cfg


def _bin(tool: str) -> str:
    return str(Path(PY).parent / tool)


def run_module(name: str, fresh: bool) -> float:
    """Baseline, then every pending mutant of one module. Returns the seconds it took."""
    session = OUT / (f"{name}.sqlite")
    t0 = time.monotonic()
    base = subprocess.run(test_command(name).split(), cwd=TREE, capture_output=True,
                          text=True)
    took = time.monotonic() - t0
    if base.returncode != 0:
        raise SystemExit(f"mutation: the unmutated tests fail for {name}:\n"
                         f"{base.stdout + base.stderr}")
    cfg = config(name, max(20.0, 10 * took))
    if fresh or not session.exists():
        subprocess.run([_bin("cosmic-ray"), "init", str(cfg), str(session), "--force"],
                       cwd=TREE, check=True)
        subprocess.run([_bin("cr-filter-operators"), str(session), str(cfg)], cwd=TREE,
                       check=True)
    t0 = time.monotonic()
    subprocess.run(["nice", "-n", "10", _bin("cosmic-ray"), "exec", str(cfg), str(session)],
                   cwd=TREE, check=True)
    return time.monotonic() - t0


def recheck_module(name: str) -> float:
    """The session's survivors again, one by one in TREE, against the current tests; each
    one killed now is recorded so. Returns the seconds it took."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

    session = OUT / (f"{name}.sqlite")
    if not session.exists():
        raise SystemExit(f"mutation: no session for {name} to recheck (run it first)")
    t0 = time.monotonic()
    src = TREE / module_path(name)
    orig = src.read_text()
    cmd = ["nice", "-n", "10"] + test_command(name).split()
    with use_db(str(session), WorkDB.Mode.open) as db:
        todo = [(item, res) for item, res in db.completed_work_items
                if res.worker_outcome.value == "normal" and res.test_outcome is not None
                and res.test_outcome.value == "survived"]
        for item, res in todo:
            m = item.mutations[0]
            try:
                subprocess.run([_bin("cosmic-ray"), "apply", module_path(name),
                                m.operator_name, str(m.occurrence)], cwd=TREE, check=True,
                               capture_output=True)
                try:
                    p = subprocess.run(cmd, cwd=TREE, capture_output=True, text=True,
                                       timeout=60)
                    killed, output = p.returncode != 0, p.stdout + p.stderr
                except subprocess.TimeoutExpired:
                    killed, output = True, "timeout"
            finally:
                src.write_text(orig)
            if killed:
                db.set_result(item.job_id, WorkResult(
                    worker_outcome=WorkerOutcome.NORMAL, output=output,
                    test_outcome=TestOutcome.KILLED, diff=res.diff))
    return time.monotonic() - t0


def equivalents() -> dict[tuple[str, int, str, str], str]:
    """(module, line, operator, mutant) -> why, from docs/mutation.md's table of
    equivalents (a `|` inside the mutant written `\\|`)."""
    out: dict[tuple[str, int, str, str], str] = {}
    if not DOC.exists():
        return out
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        if len(cells) != 5 or cells[0].strip("`") not in MODULES or not cells[1].isdigit():
            continue
        op = cells[2].strip("`")
        op = op if op.startswith("core/") else "core/" + op
        mutant = cells[3].strip("`").replace("\\|", "|")
        out[(cells[0].strip("`"), int(cells[1]), op, mutant)] = cells[4]
    return out


def _mutant_line(diff: str) -> str:
    for line in diff.splitlines():
        if line.startswith("+") and not line.startswith("+++"):
            return line[1:].strip()
    return ""


def results(name: str) -> dict:
    from cosmic_ray.work_db import WorkDB, use_db

    session = OUT / (f"{name}.sqlite")
    r = {"killed": 0, "survived": [], "incompetent": 0, "skipped": 0, "pending": 0,
         "timeout": 0}
    if not session.exists():
        return r
    with use_db(str(session), WorkDB.Mode.open) as db:
        for item, res in db.completed_work_items:
            if res.worker_outcome.value == "skipped":
                r["skipped"] += 1
            elif res.test_outcome is None or res.test_outcome.value == "incompetent" \
                    or res.worker_outcome.value not in ("normal",):
                r["incompetent"] += 1
            elif res.test_outcome.value == "killed":
                r["killed"] += 1
                if res.output == "timeout":
                    r["timeout"] += 1
            else:
                m = item.mutations[0]
                r["survived"].append((m.start_pos[0], m.operator_name, m.occurrence,
                                      _mutant_line(res.diff or "")))
        r["pending"] = sum(1 for _ in db.pending_work_items)
    return r


def report(names: list[str], times: dict[str, float]) -> int:
    eq = equivalents()
    rows = ["| module | mutants | killed | survived | equivalent (docs/mutation.md) | "
            "unexplained | score | run time |", "|---|---|---|---|---|---|---|---|"]
    detail: list[str] = []
    bad = 0
    for name in names:
        r = results(name)
        total = r["killed"] + len(r["survived"])
        if not total and not r["pending"]:
            continue
        explained = [s for s in r["survived"] if (name, s[0], s[1], s[3]) in eq]
        unexplained = [s for s in r["survived"] if (name, s[0], s[1], s[3]) not in eq]
        denom = total - len(explained)
        score = 100.0 * r["killed"] / denom if denom else 100.0
        t = times.get(name)
        pending = f" (+{r['pending']} pending)" if r["pending"] else ""
        took = f"{t:.0f} s" if t is not None else "-"
        rows.append(f"| {name} | {total}{pending} | {r['killed']} | {len(r['survived'])} | "
                    f"{len(explained)} | {len(unexplained)} | {score:.1f} % | {took} |")
        bad += len(unexplained)
        if r["survived"]:
            detail.append(f"\n### {name} ({module_path(name)})\n")
            detail.append("| line | operator | mutant | verdict |")
            detail.append("|---|---|---|---|")
            for line, op, _occ, text in sorted(r["survived"]):
                why = eq.get((name, line, op, text))
                verdict = "equivalent: " + why if why else "**unexplained**"
                shown = text.replace("|", "\\|")
                detail.append(f"| {line} | {op.replace('core/', '')} | `{shown}` | {verdict} |")
        survivors = {(s[0], s[1], s[3]) for s in r["survived"]}
        for (mod, line, op, text) in eq:
            if mod == name and (line, op, text) not in survivors and not r["pending"]:
                detail.append(f"\nstale row in docs/mutation.md: {mod} line {line} {op} is "
                              "killed now")
    text = ("# Mutation score (make mutation)\n\ncosmic-ray, against tests/quick.py (the "
            "tests/mp case modules under CPython); score = killed / (mutants - equivalent)."
            "\n\n" + "\n".join(rows) + "\n\n## Survivors\n" + "\n".join(detail) + "\n")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "report.md").write_text(text)
    print("\n".join(rows))
    print("survivors and their verdicts: %s" % (OUT / "report.md"))
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", help="default: {}".format(" ".join(MODULES)))
    ap.add_argument("--fresh", action="store_true", help="start every session again")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--recheck", action="store_true",
                    help="run only the survivors again, against the tests as they are now")
    args = ap.parse_args(argv)
    names = args.modules or list(MODULES)
    for n in names:
        if n not in MODULES:
            ap.error("unknown module {} (one of {})".format(n, ", ".join(MODULES)))
    times_file = OUT / "times.txt"
    times: dict[str, float] = {}
    if times_file.exists():
        for line in times_file.read_text().splitlines():
            k, v = line.split()
            times[k] = float(v)
    if not args.report_only:
        OUT.mkdir(parents=True, exist_ok=True)
        copy_tree()
        os.environ["PYTHONDONTWRITEBYTECODE"] = "1"
        for n in names:
            print(f"mutation: {n} ...", flush=True)
            if args.recheck:
                took = recheck_module(n)
                print(f"mutation: {n}: survivors rechecked in {took:.0f} s", flush=True)
                report([n], times)
                continue
            times[n] = run_module(n, args.fresh)
            times_file.write_text("".join("{} {:.1f}\n".format(*kv) for kv in times.items()))
            report([n], times)
    return report(names if args.modules else list(MODULES), times)


if __name__ == "__main__":
    sys.exit(main())
