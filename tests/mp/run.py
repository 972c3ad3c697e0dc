"""Run every `test_*` function of one module; works under MicroPython and CPython.

    micropython tests/mp/run.py MODULE

The caller puts the module's folder and the firmware on the path (MICROPYPATH under
MicroPython; this script's own folder is on it already). Prints `PASS name` or
`FAIL name: exception` per test and exits 1 if any test failed or none was found.
"""

import sys


def run(name):
    mod = __import__(name)
    for part in name.split(".")[1:]:
        mod = getattr(mod, part)
    failed = 0
    count = 0
    for attr in sorted(dir(mod)):
        if not attr.startswith("test_"):
            continue
        fn = getattr(mod, attr)
        if not callable(fn):
            continue
        count += 1
        try:
            fn()
        except Exception as e:
            failed += 1
            print(f"FAIL {attr}: {type(e).__name__}: {e}")
            if hasattr(sys, "print_exception"):
                sys.print_exception(e)
        else:
            print(f"PASS {attr}")
    if not count:
        print(f"FAIL {name}: no test_ functions")
        return 1
    print(f"{count - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("usage: run.py MODULE")
        sys.exit(2)
    sys.exit(run(sys.argv[1]))
