"""The firmware type-checks against the MicroPython esp32 stubs (codegen/typecheck.py)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def typecheck(*files: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "codegen.typecheck", *files],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_shipping_board_and_driver() -> None:
    proc = typecheck("firmware/boards/esp32s3.py", "firmware/drivers/hx711.py")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success" in proc.stdout


def test_whole_firmware() -> None:
    proc = typecheck()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success" in proc.stdout


def test_typecheck_catches_api_misuse(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import time\n"
        "from machine import PWM, Pin\n"
        "PWM(Pin(4), frq=20000)\n"  # misspelt keyword: the stubs know machine.PWM
        "time.ticks_us() - 1\n"  # ticks are opaque: use time.ticks_diff
    )
    proc = typecheck(str(bad))
    assert proc.returncode != 0
    assert '"frq"' in proc.stdout, proc.stdout
    assert "_TicksUs" in proc.stdout, proc.stdout
