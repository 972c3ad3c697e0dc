"""Run an exported model.mpy on the MicroPython unix port: RAM cost and predictions.

Caveat: the unix port is a 64-bit build (8-byte pointers, 32-byte GC blocks, boxed floats),
so its RAM figures are an upper bound for the 32-bit ESP32-S3 (4-byte pointers, 16-byte
blocks), not a replica of it. Flash cost is simply the .mpy's size.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from codegen.errors import CodegenError
from codegen.mpy import find_tool

RESULT_TAG = "@@RESULT "

# Everything is imported and preallocated before the first mem_alloc(), so `ram_bytes`
# is what `import model` keeps alive after a collection. It all runs inside a function:
# at module level `except MemoryError as e` stores `e` in the globals dict, whose growth
# can itself fail on an exhausted heap and mask the result.
RAM_SCRIPT = """\
import gc, json, micropython, sys


def main(row):
    peak = getattr(micropython, "mem_peak", None)
    write = sys.stdout.write
    res = {"fits": False, "ram_bytes": None, "call_bytes": None, "peak": None,
           "error": None, "score": None, "baseline_bytes": None, "heap_bytes": None}
    stage = "import"
    gc.collect()
    a = gc.mem_alloc()
    try:
        import model
        gc.collect()
        b = gc.mem_alloc()
        stage = "score"
        p = model.score(row)
        gc.collect()
        res["fits"] = True
        res["ram_bytes"] = b - a
        res["call_bytes"] = gc.mem_alloc() - a
        res["score"] = p
    except MemoryError as e:
        model = p = None
        gc.collect()
        write("@@OOM ")  # the heap may still be too full to build a message
        write(stage)
        write("\\n")
        res["error"] = "MemoryError during " + stage + ": " + str(e)
    res["peak"] = peak() if peak else None
    res["baseline_bytes"] = a
    res["heap_bytes"] = gc.mem_alloc() + gc.mem_free()
    print("@@RESULT " + json.dumps(res))


main(ROW)
"""

# Rows in: one line of comma-separated ints each. Out: one line per row, the probability
# doubles as little-endian IEEE hex (exact, whatever the build's float formatting does).
PREDICT_SCRIPT = """\
import sys, struct, binascii
import model
score = model.score
write = sys.stdout.write
pack = struct.pack
hexlify = binascii.hexlify
n = 0
with open("X.txt") as f:
    for line in f:
        p = score([int(v) for v in line.split(",")])
        write(hexlify(pack("<%dd" % len(p), *p)).decode())
        write("\\n")
        n += 1
write("@@RESULT %d\\n" % n)
"""


def _run_mp(script: str, mpy_path: Path, heapsize: str, files: dict[str, str] | None = None,
            timeout: float = 120) -> subprocess.CompletedProcess[str]:
    mpy_path = Path(mpy_path)
    if not mpy_path.is_file():
        raise CodegenError(f"no such .mpy: {mpy_path}")
    with tempfile.TemporaryDirectory(prefix="mpmeasure-") as tmp:
        work = Path(tmp)
        shutil.copyfile(mpy_path, work / "model.mpy")
        (work / "run.py").write_text(script)
        for name, text in (files or {}).items():
            (work / name).write_text(text)
        env = dict(os.environ, MICROPYPATH=str(work))
        cmd = [str(find_tool("micropython")), "-X", f"heapsize={heapsize}", "run.py"]
        try:
            return subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                                  timeout=timeout, check=False)
        except subprocess.TimeoutExpired as e:
            raise CodegenError(f"micropython timed out after {timeout}s on {mpy_path}") from e


def _output(res: subprocess.CompletedProcess[str]) -> str:
    return (res.stdout[-2000:] + res.stderr[-2000:]).strip()


def measure_model_ram(mpy_path: Path, heapsize: str = "192K", *,
                      row: Sequence[int] | None = None, n_features: int = 8) -> dict[str, Any]:
    """Import `mpy_path` as `model` under `micropython -X heapsize=...` and call score() once.

    Returns {fits, ram_bytes (kept by the import), call_bytes (after one score() call),
    peak (micropython.mem_peak(), whole run incl. interpreter start-up), baseline_bytes,
    heap_bytes, mpy_bytes, heapsize, error, score}. A MemoryError, even one so early that the
    script never reports, gives fits=False with the error text; any other failure raises.
    """
    values = [int(v) for v in (row if row is not None else [0] * n_features)]
    res = _run_mp(RAM_SCRIPT.replace("ROW", repr(values)), mpy_path, heapsize)
    tagged = [ln for ln in res.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if tagged:
        out: dict[str, Any] = json.loads(tagged[-1][len(RESULT_TAG):])
    elif "MemoryError" in res.stdout + res.stderr:
        stage = re.search(r"^@@OOM (\w+)", res.stdout, re.M)
        where = f" during {stage.group(1)}" if stage else ""
        out = {"fits": False, "ram_bytes": None, "call_bytes": None, "peak": None,
               "error": f"MemoryError{where} (heap too full to report): {_output(res)}"}
    else:
        raise CodegenError(f"micropython failed on {mpy_path} (exit {res.returncode}):\n"
                           f"{_output(res)}")
    out.update(heapsize=heapsize, mpy_bytes=Path(mpy_path).stat().st_size)
    return out


def _rows_text(X: np.ndarray) -> str:
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] == 0:
        raise CodegenError(f"X must be a non-empty 2-D array, got shape {X.shape}")
    Xi = np.rint(X).astype(np.int64)
    if not np.array_equal(Xi, X):
        raise CodegenError("X must hold integer values (the device feeds ints to score())")
    return "\n".join(",".join(map(str, r)) for r in Xi.tolist()) + "\n"


def mp_predict(mpy_path: Path, X: np.ndarray, heapsize: str = "192K",
               timeout: float = 120) -> np.ndarray:
    """model.score() of every row of X, computed by MicroPython: (n_rows, n_classes) float64."""
    text = _rows_text(X)
    res = _run_mp(PREDICT_SCRIPT, mpy_path, heapsize, {"X.txt": text}, timeout)
    lines = res.stdout.splitlines()
    n = len(np.asarray(X))
    if res.returncode != 0 or not lines or lines[-1] != f"{RESULT_TAG}{n}":
        raise CodegenError(f"micropython prediction failed on {mpy_path} "
                           f"(exit {res.returncode}):\n{_output(res)}")
    raw = bytes.fromhex("".join(lines[:-1]))
    return np.frombuffer(raw, dtype="<f8").reshape(n, -1).copy()
