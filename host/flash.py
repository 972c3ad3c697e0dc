"""Build the firmware image and install it, with a model package, into a board's flash.

The image is what the device runs: every firmware module compiled by mpy-cross (the
device never compiles source, which would not fit its heap), the chosen board module as
`board.mpy`, and `main.py` as source (MicroPython boots it by name). The emulated board's
flash is a folder; the same tree goes to a real board with mpremote (codegen issue).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from codegen.mpy import compile_mpy

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
BOARDS = ("esp32s3", "emu")


def build_image(board: str, out: Path, march: str | None = None) -> Path:
    """Compile firmware/ for `board` into `out` (emptied first). Returns `out`."""
    if board not in BOARDS:
        raise ValueError(f"unknown board {board!r}; choose one of {', '.join(BOARDS)}")
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for pkg in ("core", "drivers"):
        for src in sorted((FIRMWARE / pkg).glob("*.py")):
            compile_mpy(src, out / pkg / (src.stem + ".mpy"), march=march)
    compile_mpy(FIRMWARE / "boards" / f"{board}.py", out / "board.mpy", march=march)
    shutil.copy2(FIRMWARE / "main.py", out / "main.py")
    return out


def install_emulated(
    image: Path, flash: Path, package: Path | None = None, config: dict | None = None
) -> Path:
    """Copy an image (and a model package, and config.json) into an emulated flash."""
    flash.mkdir(parents=True, exist_ok=True)
    for item in image.iterdir():
        dst = flash / item.name
        if item.is_dir():
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(item, dst)
        else:
            shutil.copy2(item, dst)
    if package is not None:
        dst = flash / "package"
        shutil.rmtree(dst, ignore_errors=True)
        dst.mkdir()
        for name in ("manifest.json", "model.mpy"):
            shutil.copy2(package / name, dst / name)
    if config is not None:
        (flash / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True))
    return flash


def flash_bytes(flash: Path) -> int:
    return sum(p.stat().st_size for p in flash.rglob("*") if p.is_file())
