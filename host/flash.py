"""Build the firmware image and install it, with a model package, into a board's flash.

The image is what the device runs: every firmware module compiled by mpy-cross (the
device never compiles source, which would not fit its heap), the chosen board module as
`board.mpy`, and `main.py` as source (MicroPython boots it by name). The emulated board's
flash is a folder; the same tree goes to a real board with mpremote (codegen issue).
"""

from __future__ import annotations

import json
import platform
import shutil
from pathlib import Path

from codegen.mpy import compile_mpy

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
BOARDS = ("esp32s3", "emu")
EMU_BLUETOOTH = Path(__file__).resolve().parent.parent / "hil" / "mp" / "bluetooth.py"


def native_arch(board: str) -> str:
    """mpy-cross -march for a board: the ESP32-S3's Xtensa, or this host's CPU for the
    emulator (the unix port runs natively)."""
    if board == "esp32s3":
        return "xtensawin"
    machine = platform.machine()
    return {"x86_64": "x64", "AMD64": "x64", "aarch64": "aarch64", "i686": "x86"}.get(
        machine, "x64")


def build_image(board: str, out: Path, march: str | None = None) -> Path:
    """Compile firmware/ for `board` into `out` (emptied first). Returns `out`."""
    if board not in BOARDS:
        raise ValueError(f"unknown board {board!r}; choose one of {', '.join(BOARDS)}")
    if march is None:  # native/viper code must target the CPU that will run it
        march = native_arch(board)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for pkg in ("core", "drivers"):
        for src in sorted((FIRMWARE / pkg).glob("*.py")):
            compile_mpy(src, out / pkg / (src.stem + ".mpy"), march=march)
    compile_mpy(FIRMWARE / "boards" / f"{board}.py", out / "board.mpy", march=march)
    if board == "emu":  # the unix port has no radio: the emulator's bluetooth module
        compile_mpy(EMU_BLUETOOTH, out / "bluetooth.mpy", march=march)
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
