"""The fast unit tests under CPython, without pytest: every `test_` function of the named
interpreter-neutral case modules (tests/mp), in order, stopping at the first failure.

    python -m tests.quick control_cases safety_cases ...

Exit 0 when every case passed, 1 at the first that failed (its name and error printed).
It is what `make mutation` runs against each mutant (tests/mutation.py): a mutant is
killed by the first case it breaks, so the case modules that watch a module come first.
The same cases run under pytest and under MicroPython in tests/test_core_cases.py.
"""

from __future__ import annotations

import importlib
import os
import sys
import tempfile
from pathlib import Path

MP_DIR = Path(__file__).resolve().parent / "mp"


def run(modules: list[str]) -> int:
    from host import firmware  # noqa: F401  (firmware/ and the micropython shim on the path)

    if str(MP_DIR) not in sys.path:
        sys.path.insert(0, str(MP_DIR))
    n = 0
    with tempfile.TemporaryDirectory(prefix="ortho_quick_") as tmp:
        os.environ["ORTHO_TMP"] = tmp
        for name in modules:
            mod = importlib.import_module(name)
            for attr in sorted(a for a in dir(mod) if a.startswith("test_")):
                try:
                    getattr(mod, attr)()
                except BaseException as e:  # a mutant may raise anything, SystemExit too
                    print(f"FAIL {name}.{attr}: {type(e).__name__}: {e}")
                    return 1
                n += 1
    print(f"{n} cases passed")
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 2:
        print(__doc__)
        sys.exit(2)
    sys.exit(run(sys.argv[1:]))
