"""Run a model on the MicroPython unix port: RAM cost and predictions.

A `Loader` says how a script gets `score`: `m2cgen_loader` imports m2cgen's module (.mpy,
or .py for the source baseline), `compact_loader` loads forest.bin with the firmware's
own core.forest, compiled as for the image.

The interpreter is codegen.unixport's: the device's v1.28.0 as a 32-bit build with the
firmware frozen in (4-byte pointers, 16-byte GC blocks, core.forest's code in flash), so
RAM figures are the ESP32-S3's. On the 64-bit fallback they are an upper bound (8-byte
pointers, 32-byte blocks). Flash cost is simply the files' size.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from codegen import unixport
from codegen.errors import CodegenError
from codegen.mpy import compile_mpy, is_native, mpy_cross_version

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
CACHE = Path(tempfile.gettempdir()) / "orthosis-mpy-cache"

RESULT_TAG = "@@RESULT "

# Everything is imported and preallocated before the first mem_alloc(), so `ram_bytes`
# is what `import model` keeps alive after a collection. It all runs inside a function:
# at module level `except MemoryError as e` stores `e` in the globals dict, whose growth
# can itself fail on an exhausted heap and mask the result.
RAM_SCRIPT = """\
import gc, json, micropython, sys
SETUP

INFO = {}


def load():
LOAD


def frame_alloc(score, row):
    # what a frame costs the heap: core.intent.Classifier.p_open, the firmware's own
    try:
        from core import intent
    except ImportError:  # an interpreter without the firmware: not measured
        return None
    p_open = intent.Classifier(score, 1).p_open
    p_open(row)
    gc.collect()
    gc.disable()  # one call's garbage counted whole, never collected meanwhile
    try:
        c = gc.mem_alloc()
        for _ in range(4):
            p_open(row)
        return (gc.mem_alloc() - c) // 4
    except MemoryError:  # no room for four frames' garbage: not measured, not a refusal
        return None
    finally:
        gc.enable()


def main(row):
    peak = getattr(micropython, "mem_peak", None)
    write = sys.stdout.write
    res = {"fits": False, "ram_bytes": None, "call_bytes": None, "peak": None,
           "error": None, "score": None, "baseline_bytes": None, "heap_bytes": None,
           "alloc_per_call": None, "alloc_per_frame": None}
    stage = "import"
    gc.collect()
    a = gc.mem_alloc()
    try:
        score = load()
        gc.collect()
        b = gc.mem_alloc()
        stage = "score"
        p = list(score(row))
        gc.collect()
        res["fits"] = True
        res["ram_bytes"] = b - a
        res["call_bytes"] = gc.mem_alloc() - a
        res["score"] = p
        c = gc.mem_alloc()
        score(row)
        res["alloc_per_call"] = gc.mem_alloc() - c
        stage = "frame"
        res["alloc_per_frame"] = frame_alloc(score, row)
    except MemoryError as e:
        score = p = None
        gc.collect()
        write("@@OOM ")  # the heap may still be too full to build a message
        write(stage)
        write("\\n")
        res["error"] = "MemoryError during " + stage + ": " + str(e)
    res["peak"] = peak() if peak else None
    res["baseline_bytes"] = a
    res["heap_bytes"] = gc.mem_alloc() + gc.mem_free()
    res.update(INFO)
    print("@@RESULT " + json.dumps(res))


main(ROW)
"""

# Rows in: one line of comma-separated ints each. Out: one line per row, the probability
# doubles as little-endian IEEE hex (exact, whatever the build's float formatting does).
PREDICT_SCRIPT = """\
import sys, struct, binascii
INFO = {}


def load():
LOAD


score = load()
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


@dataclass(frozen=True)
class Loader:
    """How a MicroPython script gets `score`: files copied into its folder (relative path ->
    source) and the body of its `load()` (statements indented 4 spaces, returning score;
    they may record facts in the dict INFO, reported with the RAM figures)."""

    files: dict[str, Path]
    body: str
    name: str = "model"
    setup: str = ""  # module-level imports of the firmware's own code, before the baseline:
    # the model's RAM is what loading it keeps alive, not the firmware modules it goes
    # through (core.forest's import is 1040 B of module objects, on the device at boot)

    def flash_bytes(self, names: Sequence[str] | None = None) -> int:
        return sum(Path(p).stat().st_size for n, p in self.files.items()
                   if names is None or n in names)


def m2cgen_loader(path: Path) -> Loader:
    """m2cgen's module as `model`: a .mpy (what the device imports) or the .py source."""
    path = Path(path)
    return Loader({"model" + path.suffix: path}, "    import model\n    return model.score",
                  str(path))


def compact_loader(forest_bin: Path, fast: bool = True, march: str | None = None,
                   interp: unixport.Interpreter | None = None) -> Loader:
    """forest.bin through the firmware's own core.forest: the frozen one where the
    interpreter has the firmware in it (in flash, as on a board), else compiled as for the
    image (the viper walk for `march`, default that unix port's architecture)."""
    interp = interp or unixport.select()
    files: dict[str, Path] = {"forest.bin": Path(forest_bin)}
    if not interp.frozen:
        files.update(firmware_modules(("core/__init__.py", "core/forest.py",
                                       "core/forest_viper.py"), march or unix_march(interp)))
    body = ("    from core import forest\n"
            f"    f = forest.load('forest.bin', {bool(fast)})\n"
            "    INFO['fast'] = f.fast\n"
            "    return f")  # callable like score(), with permille() for core.intent
    return Loader(files, body, str(forest_bin), "from core import forest")


def native_loader(path: Path) -> Loader:
    """A native model module as core.modelpkg hands it to core.intent: callable, with its
    integer permille()."""
    return Loader({"model.mpy": Path(path)}, "    import model\n    from core.modelpkg import "
                  "_Native\n    return _Native(model)", str(path), "import core.modelpkg")


def unix_march(interp: unixport.Interpreter | None = None) -> str | None:
    """mpy-cross -march matching a MicroPython unix port (default the selected one), from
    its sys.implementation._mpy."""
    path = (interp or unixport.select()).path
    if path not in _UNIX_MARCH:
        res = subprocess.run([str(path), "-c", "import sys; print(sys.implementation._mpy)"],
                             capture_output=True, text=True, check=False)
        try:
            arch = int(res.stdout.strip()) >> 10
        except ValueError:
            arch = 0
        _UNIX_MARCH[path] = MARCH_BY_CODE.get(arch, "")
    return _UNIX_MARCH[path] or None


# MP_NATIVE_ARCH_* codes (py/persistentcode.h) -> mpy-cross -march names
MARCH_BY_CODE = {1: "x86", 2: "x64", 3: "armv6", 4: "armv6m", 5: "armv7m", 6: "armv7em",
                 7: "armv7emsp", 8: "armv7emdp", 9: "xtensa", 10: "xtensawin", 11: "rv32imc",
                 12: "rv64imc"}
_UNIX_MARCH: dict[Path, str] = {}


def firmware_modules(names: Sequence[str], march: str | None = None) -> dict[str, Path]:
    """firmware/<name> compiled to .mpy (native modules for `march`, default the unix
    port's), cached by content under the system temp dir. Returns {relative .mpy: path}."""
    march = march or unix_march()
    out: dict[str, Path] = {}
    for name in names:
        src = FIRMWARE / name
        text = src.read_bytes()
        native = is_native(text)
        if native and march is None:
            continue  # no native emitter for this interpreter: core.forest falls back
        salt = f"{mpy_cross_version()} {march if native else ''}".encode()
        key = hashlib.sha256(text + salt).hexdigest()
        dst = CACHE / key[:16] / (Path(name).stem + ".mpy")
        if not dst.is_file():  # compiled beside, then renamed: concurrent runs never see half
            tmp = dst.with_name(f".{dst.name}.{os.getpid()}")
            compile_mpy(src, tmp, march=march if native else None)
            os.replace(tmp, dst)
        out[str(Path(name).with_suffix(".mpy"))] = dst
    return out


def _run_mp(script: str, loader: Loader, heapsize: str, files: dict[str, str] | None = None,
            timeout: float = 120, interp: unixport.Interpreter | None = None
            ) -> subprocess.CompletedProcess[str]:
    script = script.replace("LOAD", loader.body).replace("SETUP", loader.setup)
    with tempfile.TemporaryDirectory(prefix="mpmeasure-") as tmp:
        work = Path(tmp)
        for rel, src in loader.files.items():
            src = Path(src)
            if not src.is_file():
                raise CodegenError(f"no such file: {src}")
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, work / rel)
        (work / "run.py").write_text(script)
        for name, text in (files or {}).items():
            (work / name).write_text(text)
        env = dict(os.environ, MICROPYPATH=str(work) + ":.frozen")
        cmd = [str((interp or unixport.select()).path), "-X", f"heapsize={heapsize}", "run.py"]
        try:
            return subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                                  timeout=timeout, check=False)
        except subprocess.TimeoutExpired as e:
            raise CodegenError(f"micropython timed out after {timeout}s on {loader.name}") from e


def _output(res: subprocess.CompletedProcess[str]) -> str:
    return (res.stdout[-2000:] + res.stderr[-2000:]).strip()


def measure_ram(loader: Loader, heapsize: str = "192K", *, row: Sequence[int] | None = None,
                n_features: int = 8, timeout: float = 120,
                interp: unixport.Interpreter | None = None) -> dict[str, Any]:
    """Load the model under `micropython -X heapsize=...` and call score() twice.

    Returns {fits, ram_bytes (kept by the load), call_bytes (after one score() call),
    alloc_per_call (bytes one more score() call allocates), alloc_per_frame (bytes one
    core.intent.Classifier.p_open call allocates: the per-frame path), peak (micropython.mem_peak(),
    whole run incl. interpreter start-up), baseline_bytes, heap_bytes, heapsize, error,
    score, and what the loader put in INFO}. A MemoryError, even one so early that the
    script never reports, gives fits=False with the error text; any other failure raises.
    """
    values = [int(v) for v in (row if row is not None else [0] * n_features)]
    res = _run_mp(RAM_SCRIPT.replace("ROW", repr(values)), loader, heapsize, timeout=timeout,
                  interp=interp)
    tagged = [ln for ln in res.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if tagged:
        out: dict[str, Any] = json.loads(tagged[-1][len(RESULT_TAG):])
    elif "MemoryError" in res.stdout + res.stderr:
        stage = re.search(r"^@@OOM (\w+)", res.stdout, re.M)
        where = f" during {stage.group(1)}" if stage else ""
        out = {"fits": False, "ram_bytes": None, "call_bytes": None, "peak": None,
               "error": f"MemoryError{where} (heap too full to report): {_output(res)}"}
    else:
        raise CodegenError(f"micropython failed on {loader.name} (exit {res.returncode}):\n"
                           f"{_output(res)}")
    out["heapsize"] = heapsize
    return out


def measure_model_ram(mpy_path: Path, heapsize: str = "192K", *,
                      row: Sequence[int] | None = None, n_features: int = 8) -> dict[str, Any]:
    """measure_ram of an m2cgen .mpy imported as `model`; adds mpy_bytes."""
    out = measure_ram(m2cgen_loader(mpy_path), heapsize, row=row, n_features=n_features)
    out["mpy_bytes"] = Path(mpy_path).stat().st_size
    return out


def _rows_text(X: np.ndarray) -> str:
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] == 0:
        raise CodegenError(f"X must be a non-empty 2-D array, got shape {X.shape}")
    Xi = np.rint(X).astype(np.int64)
    if not np.array_equal(Xi, X):
        raise CodegenError("X must hold integer values (the device feeds ints to score())")
    return "\n".join(",".join(map(str, r)) for r in Xi.tolist()) + "\n"


def predict(loader: Loader, X: np.ndarray, heapsize: str = "192K",
            timeout: float = 120) -> np.ndarray:
    """score() of every row of X, computed by MicroPython: (n_rows, n_classes) float64."""
    text = _rows_text(X)
    res = _run_mp(PREDICT_SCRIPT, loader, heapsize, {"X.txt": text}, timeout)
    lines = res.stdout.splitlines()
    n = len(np.asarray(X))
    if res.returncode != 0 or not lines or lines[-1] != f"{RESULT_TAG}{n}":
        raise CodegenError(f"micropython prediction failed on {loader.name} "
                           f"(exit {res.returncode}):\n{_output(res)}")
    raw = bytes.fromhex("".join(lines[:-1]))
    return np.frombuffer(raw, dtype="<f8").reshape(n, -1).copy()


def mp_predict(mpy_path: Path, X: np.ndarray, heapsize: str = "192K",
               timeout: float = 120) -> np.ndarray:
    """model.score() of every row of X for an m2cgen .mpy, computed by MicroPython."""
    return predict(m2cgen_loader(mpy_path), X, heapsize, timeout)
