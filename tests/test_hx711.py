"""HX711 driver: the cases in tests/mp/hx711_cases.py, under CPython and the MicroPython VM."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from host import firmware  # noqa: F401  (puts firmware/ and the micropython shim on sys.path)

ROOT = Path(__file__).resolve().parent.parent
MP_DIR = ROOT / "tests" / "mp"
MICROPYTHON = Path(sys.executable).parent / "micropython"

if str(MP_DIR) not in sys.path:
    sys.path.insert(0, str(MP_DIR))

import hx711_cases  # noqa: E402

CASES = sorted(n for n in dir(hx711_cases) if n.startswith("test_"))


@pytest.mark.parametrize("name", CASES)
def test_cpython(name: str) -> None:
    getattr(hx711_cases, name)()


def run_micropython(module: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["MICROPYPATH"] = os.pathsep.join([str(ROOT / "firmware"), str(MP_DIR)])
    return subprocess.run(
        [str(MICROPYTHON), str(MP_DIR / "run.py"), module],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_micropython() -> None:
    assert MICROPYTHON.exists(), f"no MicroPython unix port at {MICROPYTHON}"
    proc = run_micropython("hx711_cases")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for name in CASES:
        assert f"PASS {name}" in proc.stdout, out
