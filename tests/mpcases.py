"""Run the interpreter-neutral case modules in tests/mp under CPython and MicroPython."""

import importlib
import os
import subprocess
import sys
from pathlib import Path

from codegen import unixport
from host import firmware  # noqa: F401  (puts firmware/ and the micropython shim on sys.path)

ROOT = Path(__file__).resolve().parent.parent
MP_DIR = ROOT / "tests" / "mp"
MICROPYTHON = unixport.select().path

if str(MP_DIR) not in sys.path:
    sys.path.insert(0, str(MP_DIR))


def cases(module: str) -> list[str]:
    mod = importlib.import_module(module)
    return sorted(n for n in dir(mod) if n.startswith("test_"))


def run_case(module: str, name: str) -> None:
    getattr(importlib.import_module(module), name)()


def run_micropython(module: str, tmp: Path, heap: str = "192K",
                    firmware_dir: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["MICROPYPATH"] = os.pathsep.join([str(firmware_dir or ROOT / "firmware"),
                                          str(MP_DIR)])
    env["ORTHO_TMP"] = str(tmp)
    return subprocess.run(
        [str(MICROPYTHON), "-X", f"heapsize={heap}", str(MP_DIR / "run.py"), module],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )
