"""Model backends side by side: speed, RAM and flash for forests of 10, 30 and 100 trees.

    python -m codegen.bench [--build build/bench] [--trees 10,30,100] [--depth 8]

Forests are trained as the demo trains them (first half of SESSION, depth 8, seed 0) and
timed on the other half's feature frames, through core.intent.Classifier.p_open (what a
frame costs the device: m2cgen's score and its float, or the integer permille of the
compact forest and of the native module). Backends, in one process, on each interpreter:
  m2cgen .mpy     m2cgen's Python compiled by mpy-cross (shipped only when asked for)
  compact         forest.bin walked by core.forest in bytecode
  compact viper   the same arrays walked by core.forest_viper (native code): what auto ships
  native          m2cgen's C as a native module (.mpy with x86 code; the 32-bit build only)
and the C backend natively (gcc -O2, ns per call, no ctypes in the loop).

Interpreters: the device's v1.28.0 as a 32-bit build with the firmware frozen in (the
device-representative figures), and the 64-bit wrapper while it exists (labelled). Every
figure is taken at the esp32s3 heap (192 KiB), not a large one: a big heap slows the
allocating backends' collections and would inflate the ratios. RAM is what the loaded
model holds; flash the bytes the device stores. Every backend's decisions are compared
with scikit-learn's. Speeds are ratios against m2cgen .mpy on the same interpreter in the
same run; figures of this host's unix port, not of the MCU.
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

from codegen import c_backend, compact, native, unixport
from codegen.budget import ram_note
from codegen.errors import CodegenError
from codegen.export import generate_source
from codegen.measure import (
    RESULT_TAG,
    Loader,
    _output,
    _rows_text,
    _run_mp,
    compact_loader,
    firmware_modules,
    m2cgen_loader,
    measure_ram,
    native_loader,
    unix_march,
)
from codegen.mpy import compile_mpy

FIT_HEAP = "192K"
ROWS = 100  # frames timed: their lists must fit the profile heap beside the model
PASSES = 5

TIME_SCRIPT = """\
import gc, json, sys, time
from core import intent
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
    score = load()  # first: an m2cgen import needs one large block, before the rows
    X = rows()
    clf = intent.Classifier(score, 1)
    p_open = clf.p_open
    best = None
    for _ in range(PASSES):
        gc.collect()
        t = time.ticks_us()
        for x in X:
            p_open(x)
        dt = time.ticks_diff(time.ticks_us(), t)
        best = dt if best is None or dt < best else best
    dec = bytearray(len(X))
    i = 0
    for x in X:
        p = score(x)
        dec[i] = 1 if p[1] > p[0] else 0
        i += 1
    n = min(len(X), 20)  # collections off: m2cgen's garbage must fit the heap meanwhile
    gc.collect()
    gc.disable()
    a = gc.mem_alloc()
    for k in range(n):
        p_open(X[k])
    alloc = (gc.mem_alloc() - a) / n
    gc.enable()
    res = {"us": best / len(X), "rows": len(X), "alloc": alloc}
    res.update(INFO)
    print("@@RESULT " + json.dumps(res))
    print("@@DEC " + "".join("1" if d else "0" for d in dec))


main()
"""


def time_mp(loader: Loader, X: np.ndarray, interp: unixport.Interpreter,
            passes: int = PASSES) -> dict[str, Any]:
    script = TIME_SCRIPT.replace("PASSES", str(passes))
    res = _run_mp(script, loader, FIT_HEAP, {"X.txt": _rows_text(X)}, timeout=600,
                  interp=interp)
    lines = res.stdout.splitlines()
    tagged = [ln for ln in lines if ln.startswith(RESULT_TAG)]
    dec = [ln for ln in lines if ln.startswith("@@DEC ")]
    if res.returncode != 0 or not tagged or not dec:
        raise CodegenError(f"timing {loader.name} failed ({res.returncode}):\n{_output(res)}")
    out: dict[str, Any] = json.loads(tagged[-1][len(RESULT_TAG):])
    out["decisions"] = np.frombuffer(dec[-1][6:].encode(), np.uint8) - ord("0")
    return out


interpreters = unixport.interpreters  # the device-representative 32-bit build first


def bench_forest(model, X: np.ndarray, work: Path) -> list[dict[str, Any]]:
    work.mkdir(parents=True, exist_ok=True)
    X = X[:ROWS]
    want = model.predict(X)
    rows: list[dict[str, Any]] = []
    n = int(model.n_features_in_)
    src = work / "model.py"
    src.write_text(generate_source(model))
    mpy = work / "model.mpy"
    t0 = time.perf_counter()
    compile_mpy(src, mpy)
    t_mpy = time.perf_counter() - t0
    cf = compact.from_sklearn(model)
    fb = work / "forest.bin"
    fb.write_bytes(compact.to_bytes(cf))
    nat = native.build(model, work / "native" / "model.mpy")
    for interp in interpreters():
        backends: list[tuple[str, Loader, int, str]] = [
            ("m2cgen .mpy", m2cgen_loader(mpy), mpy.stat().st_size,
             f"mpy-cross {t_mpy:.2f} s"),
            ("compact", compact_loader(fb, fast=False, interp=interp), fb.stat().st_size, ""),
            ("compact viper", compact_loader(fb, fast=True, interp=interp), fb.stat().st_size,
             ""),
        ]
        if interp.bits == 32:
            backends.append(("native", native_loader(nat), nat.stat().st_size,
                             f"{native.ARCH} code, not in the GC heap"))
        if not interp.frozen:  # core.intent (and core.modelpkg) as the image would carry them
            extra = firmware_modules(("core/__init__.py", "core/intent.py"), unix_march(interp))
            backends = [(a, Loader({**lo.files, **extra}, lo.body, lo.name, lo.setup), b, c)
                        for a, lo, b, c in backends]
        for name, loader, flash, note in backends:
            row: dict[str, Any] = {"backend": name, "interpreter": interp.label,
                                   "bits": interp.bits, "flash": flash, "note": note}
            try:
                t = time_mp(loader, X, interp)
            except CodegenError as e:
                row.update(us=None, error=str(e).splitlines()[-1][:80], decisions_equal=None)
                rows.append(row)
                continue
            r = measure_ram(loader, FIT_HEAP, n_features=n, interp=interp)
            row.update(us=t["us"], alloc_b=t["alloc"], ram=r["ram_bytes"],
                       decisions_equal=bool(np.array_equal(t["decisions"], want)),
                       viper=t.get("fast"))
            rows.append(row)
    csrc, cm = c_backend.build(model, work / "c")
    P = cm.predict_proba(X)
    rows.append({"backend": "C (gcc -O2, native)", "interpreter": "host", "bits": 64,
                 "ns": c_backend.bench_ns(csrc, X), "flash": None,
                 "decisions_equal": bool(np.array_equal(
                     model.classes_[np.argmax(P, axis=1)], want)),
                 "note": f"max |dp| vs sklearn {np.max(np.abs(P - model.predict_proba(X))):.1e}"})
    return rows


def run(session: str, trees: list[int], depth: int, build: Path) -> dict[str, Any]:
    from hil import demo
    from host import train

    split = demo.split_session(demo.DATA / session)
    X = train.frames(split.test).X
    out: dict[str, Any] = {"session": session, "depth": depth, "frames": int(len(X)),
                           "ram_note": ram_note(), "forests": []}
    for n in trees:
        model = train.train_forest(split.train, n_estimators=n, max_depth=depth, seed=0)
        nodes = int(sum(t.tree_.node_count for t in model.estimators_))
        rows = bench_forest(model, X, build / f"rf{n}d{depth}")
        out["forests"].append({"trees": n, "nodes": nodes, "rows": rows})
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(r: dict[str, Any]) -> str:
    lines = [f"model backends on {min(r['frames'], ROWS)} frames of session {r['session']} "
             f"(depth {r['depth']}), Classifier.p_open at -X heapsize={FIT_HEAP}; x m2cgen: "
             "speed against m2cgen .mpy on the same interpreter",
             f"{'trees':>5} {'nodes':>6}  {'backend':<20} {'bits':>4} {'us/inf':>8} "
             f"{'x m2cgen':>8} {'RAM B':>7} {'flash B':>8} {'alloc B':>7}  sklearn  note"]
    for f in r["forests"]:
        base = {x["bits"]: x["us"] for x in f["rows"]
                if x["backend"] == "m2cgen .mpy" and x.get("us")}
        for row in f["rows"]:
            us = row.get("us")
            ratio = base.get(row["bits"]) / us if us and base.get(row["bits"]) else None
            row["x_m2cgen"] = ratio
            timing = _fmt(us, ".2f") if "ns" not in row else f"{row['ns'] / 1000:.3f}"
            eq = "-" if row["decisions_equal"] is None else (
                "same" if row["decisions_equal"] else "DIFF")
            lines.append(
                f"{f['trees']:>5} {f['nodes']:>6}  {row['backend']:<20} {row['bits']:>4} "
                f"{timing:>8} {_fmt(ratio, '.1f'):>8} {_fmt(row.get('ram'), 'd'):>7} "
                f"{_fmt(row.get('flash'), 'd'):>8} {_fmt(row.get('alloc_b'), '.0f'):>7}  "
                f"{eq:<7}  {row.get('error') or row.get('note', '')}")
    lines.append("(bits 32: MicroPython v1.28.0 32-bit, firmware frozen in: the device-"
                 "representative figures; bits 64: the 64-bit wrapper, labelled for comparison;")
    lines.append(f" {r['ram_note']}; timings are this host's unix port, not the MCU)")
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
