"""`make fuzz`: every decoder and parser that faces the outside world, fed mutated input.

    python -m tests.fuzz [--n N] [--seed S] [--jobs J] [TARGET ...]

Device targets run in the device's own MicroPython (the 32-bit build), host targets in
this interpreter. Each prints its count, rate, memory and what it exercised; a finding
prints the target, seed and input index, and the run exits 1. Replay one with
`python -m tests.fuzz --n N --seed S TARGET` (the same count: inputs are drawn in order).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from codegen import unixport

ROOT = Path(__file__).resolve().parents[2]
DEVICE = ("frames", "myo", "app_myo", "app_myo_raw", "link", "forest", "package")
SEEDED = ("forest", "package")  # need a genuine package to mutate (tests/fuzz/seeds.py)
# through the whole App a payload costs a control step: a tenth of the inputs
SHARE = {"app_myo": 10, "app_myo_raw": 10}


SHM = Path("/dev/shm")  # the emulated flash in RAM: no disk in the fuzzer's loop


def command(target: str, n: int, seed: int, heap: str = "192K") -> list[str]:
    if target in DEVICE:
        return [str(unixport.select().path), "-X", f"heapsize={heap}",
                str(ROOT / "tests/fuzz/device.py"), target, str(n), str(seed)]
    return [sys.executable, "-m", "tests.fuzz.host", target, str(n), str(seed)]


def run(target: str, n: int, seed: int) -> tuple[int, str]:
    """One target in its own process (the device's interpreter, or this Python)."""
    env = dict(os.environ)
    env["MICROPYPATH"] = os.pathsep.join(
        str(ROOT / p) for p in ("firmware", "tests/mp", "tests/fuzz"))
    with tempfile.TemporaryDirectory(dir=SHM if SHM.is_dir() else None) as tmp:
        env["ORTHO_TMP"] = tmp
        if target in SEEDED:
            from tests.fuzz import seeds

            env["FUZZ_SEEDS"] = str(seeds.make(Path(tmp) / "seeds"))
        proc = subprocess.run(command(target, n, seed), cwd=ROOT, env=env,
                              capture_output=True, text=True)
    return proc.returncode, (proc.stdout + proc.stderr).strip()


def main(argv: list[str] | None = None) -> int:
    from tests.fuzz import host

    ap = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.split("\n")[0])
    ap.add_argument("targets", nargs="*", help="default: all")
    ap.add_argument("--n", type=int, default=1_000_000, help="inputs per target")
    ap.add_argument("--seed", type=int, default=None, help="default: from the clock")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    every = DEVICE + tuple(host.TARGETS)
    targets = args.targets or list(every)
    unknown = [t for t in targets if t not in every]
    if unknown:
        ap.error(f"unknown targets {unknown}; known: {', '.join(every)}")
    seed = args.seed if args.seed is not None else int(time.time()) % 1_000_000
    print(f"fuzz: seed {seed}, {args.n} inputs per target", flush=True)

    def one(t: str) -> tuple[str, int, str, float]:
        n = max(1, args.n // SHARE.get(t, 1))
        t0 = time.perf_counter()
        rc, out = run(t, n, seed)
        return t, rc, out, time.perf_counter() - t0

    failed = 0
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for t, rc, out, wall in pool.map(one, targets):
            print(f"{out}  [{wall:.0f} s]", flush=True)
            if rc:
                failed += 1
                print(f"replay: python -m tests.fuzz --n {args.n} --seed {seed} {t}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
