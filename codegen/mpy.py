"""Compile generated Python to MicroPython bytecode (.mpy) with mpy-cross.

The device only ever gets `model.mpy`: m2cgen's source for even a 10-tree forest does not
import under a 192 KiB MicroPython heap (the compiler's parse tree is far larger than the
bytecode), while its .mpy does.

mpy-cross has its own GC heap, 2 MiB by default (`mpy-cross -h`: `heapsize=<n> ... default
2097152`). Compiling an m2cgen forest needs about 3.1x the source size (measured: 194 KB of
source needs ~600 KiB, 568 KB needs ~1.7 MiB), so past ~650 KB of source (about 35 trees of
depth 8) the default runs out with a bare "MemoryError:". With `heap=None` we pass
`-X heapsize=` sized from the source (4x, rounded up to MiB) and double it on a MemoryError.

Compile time grows quadratically with the number of float constants (mpy-cross dedups each
new constant by a linear scan of the module's constant table): depth-8 forests of 10, 30, 60
and 100 trees take about 0.6 s, 7 s, 35 s and 113 s.
"""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
from pathlib import Path

from codegen.errors import CodegenError

MPY_CROSS_DEFAULT_HEAP = 2 * 1024 * 1024
HEAP_PER_SOURCE_BYTE = 4
MAX_AUTO_HEAP = 1024 * 1024 * 1024
MiB = 1024 * 1024


def find_tool(name: str) -> Path:
    """`name` next to the running interpreter (the venv's bin), else on PATH."""
    local = Path(sys.executable).parent / name
    if local.is_file():
        return local
    found = shutil.which(name)
    if found is None:
        raise CodegenError(f"{name} not found next to {sys.executable} nor on PATH")
    return Path(found)


@functools.cache
def mpy_cross_version() -> str:
    """E.g. 'MicroPython v1.29.0 on 2026-08-29; mpy-cross emitting mpy v6.3'."""
    res = subprocess.run([str(find_tool("mpy-cross")), "--version"], capture_output=True,
                         text=True, check=False)
    return res.stdout.strip() or res.stderr.strip()


@functools.cache
def drops_source_lines() -> bool:
    """Whether this mpy-cross can leave out line-number tables (`-X no-source-lines`, from
    v1.29; the pinned v1.28.0 always writes them, so the saving is simply not had)."""
    res = subprocess.run([str(find_tool("mpy-cross")), "-h"], capture_output=True, text=True,
                         check=False)
    return "no-source-lines" in res.stdout + res.stderr


def auto_heap(src_bytes: int) -> int | None:
    """Heap to pass for a source of that size; None when mpy-cross's default suffices."""
    need = HEAP_PER_SOURCE_BYTE * src_bytes
    if need <= MPY_CROSS_DEFAULT_HEAP:
        return None
    return -(-need // MiB) * MiB


def _run(src: Path, dst: Path, march: str | None, heap: str | None,
         source_lines: bool) -> subprocess.CompletedProcess[str]:
    cmd = [str(find_tool("mpy-cross")), "-s", src.name, "-o", str(dst)]
    if march:
        cmd.append(f"-march={march}")
    if heap:
        cmd += ["-X", f"heapsize={heap}"]
    if not source_lines and drops_source_lines():
        cmd += ["-X", "no-source-lines"]
    cmd.append(str(src))
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def _failure(src: Path, heap: str | None, res: subprocess.CompletedProcess[str]) -> CodegenError:
    out = (res.stderr + res.stdout).strip() or f"exit status {res.returncode}"
    hint = ""
    if "MemoryError" in out:
        hint = " (mpy-cross ran out of its own heap; pass a larger heap=, e.g. '64M')"
    used = heap or f"default {MPY_CROSS_DEFAULT_HEAP}"
    return CodegenError(f"mpy-cross failed on {src} (heapsize {used}){hint}:\n{out}")


def compile_mpy(src: Path, dst: Path, march: str | None = None, heap: str | None = None,
                *, source_lines: bool = True) -> Path:
    """Compile `src` to `dst` and return `dst`.

    `march` only matters for native code; plain bytecode is the same for every target.
    `heap` is mpy-cross's `-X heapsize=` ('4M', '8388608'); None sizes it automatically.
    The embedded source name is `src.name`, so the output does not depend on the build dir.
    `source_lines=False` drops the line-number table (~6% smaller .mpy, ~4% less import RAM)
    where mpy-cross can (drops_source_lines).
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise CodegenError(f"no such source file: {src}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    auto = heap is None
    size = auto_heap(src.stat().st_size) if auto else None
    dst.unlink(missing_ok=True)
    while True:
        used = heap if not auto else (str(size) if size else None)
        res = _run(src, dst, march, used, source_lines)
        if res.returncode == 0 and dst.is_file():
            return dst
        failed_oom = "MemoryError" in res.stderr + res.stdout
        if not (auto and failed_oom) or (size or 0) >= MAX_AUTO_HEAP:
            raise _failure(src, used, res)
        size = 2 * (size or MPY_CROSS_DEFAULT_HEAP)


def is_native(source: bytes | str) -> bool:
    """Whether module source uses the native or viper emitter (needs a -march)."""
    if isinstance(source, str):
        source = source.encode()
    return b"@micropython.viper" in source or b"@micropython.native" in source
