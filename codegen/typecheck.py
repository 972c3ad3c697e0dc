"""Type-check the firmware against the MicroPython esp32 stubs: `python -m codegen.typecheck`.

The stubs (`micropython-esp32-stubs`, and its dependency `micropython-stdlib-stubs`) are meant
to *replace* typeshed's stdlib: MicroPython's `time`, `os`, `sys` ... differ from CPython's.
Installed as they are, mypy cannot use them: the esp32 modules are loose `.pyi` files in
site-packages (no `py.typed`, so mypy ignores them) and the stdlib copy sits in
`site-packages/stdlib`. Putting site-packages on MYPYPATH drags in every CPython package.

So this module assembles one typeshed-layout folder, `build/typecheck/typeshed-<versions>/`:
`stdlib/` is the stdlib-stubs copy overlaid with the esp32 stubs (which win, e.g. `time`)
plus the shared `_mpy_shed` helpers, with every added module appended to `stdlib/VERSIONS`
(mypy treats a module missing there as absent); `stubs/mypy-extensions` comes along. mypy
then runs with `--custom-typeshed-dir` on it and `no_site_packages` (firmware/mypy.ini), so
firmware code sees MicroPython's API and nothing of CPython's. Errors inside the stubs
themselves (there are a few) are silenced because mypy treats typeshed as stdlib.

`main.py` does `import board`, which only exists on the device; a generated `board.pyi`
re-exporting `boards.esp32s3` (the shipping board) stands in for it.

Prints mypy's report and exits with its status (non-zero on any error).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path, PurePosixPath

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware"
CONFIG = FIRMWARE / "mypy.ini"
BUILD = ROOT / "build" / "typecheck"

BOARD_STUB_DIST = "micropython-esp32-stubs"
STDLIB_STUB_DIST = "micropython-stdlib-stubs"
# Pyright's convention for MicroPython builtins (`const`, ...); mypy would see a module.
SKIP = {"__builtins__.pyi"}
# What gets checked, relative to firmware/; missing ones are skipped.
SOURCES = ("core", "drivers", "boards", "main.py")
BOARD_SHIM = "from boards.esp32s3 import *\nfrom boards.esp32s3 import Board as Board\n"


def _stub_files(dist_name: str) -> list[tuple[PurePosixPath, Path]]:
    try:
        dist = metadata.distribution(dist_name)
    except metadata.PackageNotFoundError:
        raise SystemExit(f"typecheck: {dist_name} is not installed (pip install it)") from None
    out = []
    for f in dist.files or ():
        rel = PurePosixPath(str(f))
        if rel.suffix == ".pyi" or rel.name == "VERSIONS":
            out.append((rel, Path(str(dist.locate_file(f)))))
    return out


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src, dst)  # keeps mtimes, so mypy's cache stays valid


def build_typeshed() -> Path:
    """The typeshed folder for the installed stub versions, built once."""
    key = "-".join(metadata.version(d) for d in (BOARD_STUB_DIST, STDLIB_STUB_DIST))
    target = BUILD / f"typeshed-{key}"
    if (target / "stdlib" / "VERSIONS").exists():
        return target
    tmp = BUILD / f".typeshed-{key}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    added: set[str] = set()
    versions = None
    for dist_name in (STDLIB_STUB_DIST, BOARD_STUB_DIST):  # board stubs override stdlib ones
        for rel, src in _stub_files(dist_name):
            top = rel.parts[0]
            if rel.name in SKIP or top.endswith(".dist-info"):
                continue
            if top in ("stdlib", "stubs"):
                if rel.name == "VERSIONS":
                    versions = src
                    continue
                _copy(src, tmp / rel)
            else:  # a top-level module or package: put it in the stdlib
                _copy(src, tmp / "stdlib" / rel)
                added.add(top.removesuffix(".pyi"))
    if versions is None:
        raise SystemExit(f"typecheck: {STDLIB_STUB_DIST} has no stdlib/VERSIONS")
    lines = versions.read_text().splitlines()
    listed = {line.split(":")[0].strip() for line in lines if ":" in line}
    lines += [f"{name}: 3.0-" for name in sorted(added - listed)]
    (tmp / "stdlib" / "VERSIONS").write_text("\n".join(lines) + "\n")
    try:
        tmp.rename(target)
    except OSError:  # another run got there first
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def sources(paths: list[str] | None = None) -> list[Path]:
    if paths:
        return [Path(p).resolve() for p in paths]
    out = []
    for name in SOURCES:
        p = FIRMWARE / name
        if p.is_dir():
            out += sorted(f for f in p.rglob("*.py") if "__pycache__" not in f.parts)
        elif p.is_file():
            out.append(p)
    return out


def mypy_command(files: list[Path], typeshed: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mypy",
        "--config-file",
        str(CONFIG),
        "--custom-typeshed-dir",
        str(typeshed),
        "--cache-dir",
        str(BUILD / "cache"),
        *[str(f) for f in files],
    ]


def main(argv: list[str] | None = None) -> int:
    files = sources(argv if argv is not None else sys.argv[1:])
    if not files:
        print("typecheck: no firmware sources found")
        return 1
    typeshed = build_typeshed()
    shim = BUILD / "shim"
    shim.mkdir(parents=True, exist_ok=True)
    board = shim / "board.pyi"
    if not board.exists() or board.read_text() != BOARD_SHIM:
        board.write_text(BOARD_SHIM)
    env = dict(os.environ)
    env["MYPYPATH"] = str(shim)  # firmware/ itself comes from mypy.ini
    proc = subprocess.run(mypy_command(files, typeshed), cwd=ROOT, env=env)
    return proc.returncode


if __name__ == "__main__":
    raise SystemExit(main())
