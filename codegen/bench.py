"""Model backends side by side: speed, RAM and flash for forests of 10, 30 and 100 trees.

    python -m codegen.bench [--build build/bench] [--trees 10,30,100] [--depth 8]

Forests are trained as the demo trains them (first half of SESSION, depth 8, seed 0) and
timed on the other half's feature frames. MicroPython backends run in the unix port:
  m2cgen .py      m2cgen's source imported as is (the baseline; the device cannot do this)
  m2cgen .mpy     the same compiled by mpy-cross (what the esp32s3 ships where it fits)
  compact         forest.bin walked by core.forest in bytecode
  compact viper   the same arrays walked by core.forest_viper (native code)
and the C backend natively (gcc -O2, ns per call, no ctypes in the loop).

us/inference is the best of a few passes over all frames at a large heap (timing, not
fit); RAM is what the loaded model holds, measured at the esp32s3 heap (192 KiB) where it
loads there, else at the large heap and marked; flash is the bytes the device would store.
Every backend's decisions are compared with scikit-learn's on the frames. Figures of this
host's unix port, not of the MCU; RAM from the 64-bit port is an upper bound for 32-bit.
Prints a table, writes BUILD/codegen_bench.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from codegen import c_backend, compact
from codegen.budget import RAM_NOTE
from codegen.errors import CodegenError
from codegen.export import generate_source
from codegen.measure import (
    RESULT_TAG,
    Loader,
    _output,
    _rows_text,
    _run_mp,
    compact_loader,
    m2cgen_loader,
    measure_ram,
)
from codegen.mpy import compile_mpy

FIT_HEAP = "192K"
BIG_HEAP = "32M"
PASSES = 5

TIME_SCRIPT = """\
import gc, json, sys, time
INFO = {}


def load():
LOAD


def rows():
    out = []
    with open("X.txt") as f:
        for line in f:
            out.append([int(v) for v in line.split(",")])
    return out


def main():
    X = rows()
    score = load()
    best = None
    for _ in range(PASSES):
        gc.collect()
        t = time.ticks_us()
        for x in X:
            score(x)
        dt = time.ticks_diff(time.ticks_us(), t)
        best = dt if best is None or dt < best else best
    dec = bytearray(len(X))
    i = 0
    for x in X:
        p = score(x)
        dec[i] = 1 if p[1] > p[0] else 0
        i += 1
    n = min(len(X), 200)
    gc.collect()
    gc.disable()
    a = gc.mem_alloc()
    for k in range(n):
        score(X[k])
    alloc = (gc.mem_alloc() - a) / n
    gc.enable()
    res = {"us": best / len(X), "rows": len(X), "alloc": alloc}
    res.update(INFO)
    print("@@RESULT " + json.dumps(res))
    print("@@DEC " + "".join("1" if d else "0" for d in dec))


main()
"""


def time_mp(loader: Loader, X: np.ndarray, passes: int = PASSES) -> dict[str, Any]:
    script = TIME_SCRIPT.replace("PASSES", str(passes))
    res = _run_mp(script, loader, BIG_HEAP, {"X.txt": _rows_text(X)}, timeout=600)
    lines = res.stdout.splitlines()
    tagged = [ln for ln in lines if ln.startswith(RESULT_TAG)]
    dec = [ln for ln in lines if ln.startswith("@@DEC ")]
    if res.returncode != 0 or not tagged or not dec:
        raise CodegenError(f"timing {loader.name} failed ({res.returncode}):\n{_output(res)}")
    out: dict[str, Any] = json.loads(tagged[-1][len(RESULT_TAG):])
    out["decisions"] = np.frombuffer(dec[-1][6:].encode(), np.uint8) - ord("0")
    return out


def ram(loader: Loader, n_features: int) -> dict[str, Any]:
    r = measure_ram(loader, FIT_HEAP, n_features=n_features)
    if r["fits"]:
        return {"ram": r["ram_bytes"], "ram_heap": FIT_HEAP, "fits_192k": True}
    big = measure_ram(loader, BIG_HEAP, n_features=n_features)
    return {"ram": big["ram_bytes"], "ram_heap": BIG_HEAP, "fits_192k": False,
            "why": r["error"]}


def bench_forest(model, X: np.ndarray, work: Path) -> list[dict[str, Any]]:
    work.mkdir(parents=True, exist_ok=True)
    want = model.predict(X)
    rows: list[dict[str, Any]] = []
    n = int(model.n_features_in_)

    def mp_row(name: str, loader: Loader, flash: int, note: str = "") -> None:
        t = time_mp(loader, X)
        r = ram(loader, n)
        rows.append({"backend": name, "us": t["us"], "alloc_b": t["alloc"], "flash": flash,
                     **r, "decisions_equal": bool(np.array_equal(t["decisions"], want)),
                     "viper": t.get("fast"), "note": note})

    src = work / "model.py"
    src.write_text(generate_source(model))
    mp_row("m2cgen .py", m2cgen_loader(src), src.stat().st_size)
    mpy = work / "model.mpy"
    t0 = time.perf_counter()
    compile_mpy(src, mpy)
    mp_row("m2cgen .mpy", m2cgen_loader(mpy), mpy.stat().st_size,
           f"mpy-cross {time.perf_counter() - t0:.2f} s")
    cf = compact.from_sklearn(model)
    fb = work / "forest.bin"
    fb.write_bytes(compact.to_bytes(cf))
    mp_row("compact", compact_loader(fb, fast=False), fb.stat().st_size)
    mp_row("compact viper", compact_loader(fb, fast=True), fb.stat().st_size)
    for r in rows[-2:]:
        r["note"] = "+ core/forest module in the image"
    csrc, cm = c_backend.build(model, work / "c")
    P = cm.predict_proba(X)
    rows.append({"backend": "C (gcc -O2, native)", "ns": c_backend.bench_ns(csrc, X),
                 "flash": None, "decisions_equal": bool(np.array_equal(
                     model.classes_[np.argmax(P, axis=1)], want)),
                 "note": f"max |dp| vs sklearn {np.max(np.abs(P - model.predict_proba(X))):.1e}"})
    return rows


def run(session: str, trees: list[int], depth: int, build: Path) -> dict[str, Any]:
    from hil import demo
    from host import train

    split = demo.split_session(demo.DATA / session)
    X = train.frames(split.test).X
    out: dict[str, Any] = {"session": session, "depth": depth, "frames": int(len(X)),
                           "ram_note": RAM_NOTE, "forests": []}
    for n in trees:
        model = train.train_forest(split.train, n_estimators=n, max_depth=depth, seed=0)
        nodes = int(sum(t.tree_.node_count for t in model.estimators_))
        rows = bench_forest(model, X, build / f"rf{n}d{depth}")
        out["forests"].append({"trees": n, "nodes": nodes, "rows": rows})
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(r: dict[str, Any]) -> str:
    lines = [f"model backends on {r['frames']} frames of session {r['session']} (depth "
             f"{r['depth']}); MicroPython unix port; RAM held once loaded at {FIT_HEAP} "
             f"(* = does not load in {FIT_HEAP}, figure at {BIG_HEAP})",
             f"{'trees':>5} {'nodes':>6}  {'backend':<20} {'us/inf':>9} {'ns/inf':>8} "
             f"{'RAM B':>9} {'flash B':>8} {'alloc B/inf':>11}  same as sklearn  note"]
    for f in r["forests"]:
        for row in f["rows"]:
            ram = "-" if row.get("ram") is None else (
                f"{row['ram']}" + ("" if row.get("fits_192k", True) else "*"))
            lines.append(
                f"{f['trees']:>5} {f['nodes']:>6}  {row['backend']:<20} "
                f"{_fmt(row.get('us'), '.1f'):>9} {_fmt(row.get('ns'), '.0f'):>8} {ram:>9} "
                f"{_fmt(row.get('flash'), 'd'):>8} {_fmt(row.get('alloc_b'), '.0f'):>11}  "
                f"{'yes' if row['decisions_equal'] else 'NO':<15}  {row.get('note', '')}")
        mp = [x for x in f["rows"] if x.get("us")]
        fastest = min(mp, key=lambda x: x["us"])
        base = next(x for x in mp if x["backend"] == "m2cgen .py")
        f["fastest"] = {"backend": fastest["backend"], "speedup_vs_py": base["us"] / fastest["us"]}
        lines.append(f"{'':>13} fastest MicroPython backend: {fastest['backend']}, "
                     f"{base['us'] / fastest['us']:.1f}x the m2cgen .py baseline")
    lines.append(f"({RAM_NOTE}; timings are this host's unix port, not the MCU)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", default="12345-1")
    ap.add_argument("--trees", default="10,30,100")
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--build", type=Path, default=Path("build/bench"))
    args = ap.parse_args(argv)
    trees = [int(t) for t in args.trees.split(",") if t]
    r = run(args.session, trees, args.depth, args.build / "codegen")
    print(table(r))
    path = args.build / "codegen_bench.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(r, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
