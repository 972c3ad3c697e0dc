"""MicroPython's own Bluetooth tests against the emulated `bluetooth` module.

    python -m hil.conformance [--out build/conformance] [TEST ...]

Runs tests/multi_bluetooth/*.py of the vendored v1.28.0 with its own driver,
tests/run-multitests.py, from the unpacked tree under build/ (nothing of it is copied
here), unchanged and against the upstream .exp files: two instances of the device's
MicroPython (the emulator's interpreter, the emulated module frozen in), each a device
on the emulated radio (hil/radio.py, reached through hil/mp/radiolink.py). Prints and
writes the table (test, result, why) and exits 1 when a result differs from EXPECTED.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from codegen import unixport
from hil.radio import Radio

ROOT = Path(__file__).resolve().parent.parent
RADIOLINK_DIR = ROOT / "hil" / "mp"  # radiolink.py: the instance's MICROPYPATH finds it
TIMEOUT_S = 600

# Every upstream test, what it must give here, and why when that is not a pass.
EXPECTED: dict[str, tuple[str, str]] = {
    "ble_characteristic": ("pass", ""),
    "ble_descriptor": ("pass", ""),
    "ble_gap_advertise": ("pass", ""),
    "ble_gap_connect": ("pass", ""),
    "ble_gap_device_name": ("pass", ""),
    "ble_gap_pair": ("pass", ""),
    "ble_gap_pair_bond": ("pass", ""),
    "ble_gatt_data_transfer": ("pass", ""),
    "ble_gattc_discover_services": ("pass", ""),
    "ble_irq_calls": ("pass", ""),
    "ble_l2cap": ("skip", "L2CAP channels are not modelled (no BLE.l2cap_*; the test "
                          "skips itself, as on a port built without them)"),
    "ble_mtu": ("pass", ""),
    "ble_mtu_peripheral": ("pass", ""),
    "ble_subscribe": ("pass", ""),
    "perf_gatt_char_write": ("pass", ""),
    "perf_gatt_notify": ("pass", ""),
    "perf_l2cap": ("skip", "L2CAP channels are not modelled (skips itself)"),
    "stress_deepsleep_reconnect": (
        "not run", "needs a board that reboots: machine.deepsleep (the unix port has "
                   "none) and the driver's reboot handling, which talks to a pyboard "
                   "instance only; started on exec instances the driver waits for ever"),
    "stress_log_filesystem": ("pass", ""),
}
NOT_RUN = [t for t, (want, _) in EXPECTED.items() if want == "not run"]
_LINE = re.compile(r"^multi_bluetooth/(\w+)\.py on \S+: (pass|FAIL|skip)\s*$")


@dataclass
class Result:
    test: str
    got: str  # pass, fail, skip, not run, missing
    want: str
    why: str
    detail: str = ""  # the driver's TEST/TRUTH/DIFF output for a failure
    # an instance crashed in the first run (the driver stopped there), so this ran again:
    # the 32-bit unix port can segfault when a thread's Python stack overflows while the
    # main thread runs (ble_irq_calls overflows it in its IRQ handler on purpose; README)
    rerun: bool = False

    @property
    def ok(self) -> bool:
        return self.got == self.want


def instance_script(out: Path) -> Path:
    """What run-multitests starts for an instance (`exec:` + a path, with `-c SCRIPT`):
    the device's interpreter, finding radiolink beside its frozen modules."""
    mp = Path(unixport.select().path).resolve()
    script = Path(out).resolve() / "instance.sh"
    # one CPU per instance, as MicroPython runs on one core of the ESP32: the unix port
    # lets go of the GIL at every write to stdout, the ESP32's not for a short one, so on
    # two CPUs the main program could run in the middle of an IRQ handler's print
    cpu = "$(( $$ % $(nproc) ))"
    script.write_text(f'#!/bin/sh\nMICROPYPATH=".frozen:{RADIOLINK_DIR}" '
                      f'exec taskset -c {cpu} "{mp}" "$@"\n')
    script.chmod(0o755)
    return script


def run(tests: list[str] | None = None, out: Path = ROOT / "build" / "conformance"
        ) -> list[Result]:
    names = tests or list(EXPECTED)
    # the driver runs in the unpacked tree (cwd=tree): every path it is given is absolute
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    script = instance_script(out)
    tree = unixport.source() / "tests"
    todo = [n for n in names if n not in NOT_RUN]
    got, detail, log = _drive(todo, script, tree, out)
    crashed = [n for n in todo if n not in got]
    # upstream's waits are in real time (wait_for_event: a few seconds): on a machine
    # loaded to both cores an event has come too late once (ble_gap_advertise), so a test
    # that failed on such a wait runs once more; a fault of the emulated stack fails again
    crashed += [n for n in todo if got.get(n) == "fail"
                and any("Timeout waiting for" in ln for ln in detail.get(n, []))]
    if crashed:  # an instance died (the driver stops there): those once more, alone
        got2, detail2, log2 = _drive(crashed, script, tree, out)
        got.update(got2)
        detail.update(detail2)
        log += "\n--- re-run of " + " ".join(crashed) + " ---\n" + log2
    (out / "run-multitests.log").write_text(log)
    results = []
    for n in names:
        want, why = EXPECTED.get(n, ("pass", ""))
        g = "not run" if n in NOT_RUN else got.get(n, "missing")
        text = "\n".join(detail.get(n, []))
        if g == "missing":  # the driver never reported it: what it said last tells why
            text = f"run-multitests.py: {log[-2000:]}"
        results.append(Result(n, g, want, why, text, rerun=n in crashed))
    return results


def _drive(todo: list[str], script: Path, tree: Path, out: Path
           ) -> tuple[dict[str, str], dict[str, list[str]], str]:
    """One run of the upstream driver over `todo`: each test's result and failure lines,
    and the driver's output."""
    with Radio() as radio:
        env = dict(os.environ, ORTHO_RADIO=radio.address)
        proc = subprocess.run(
            [sys.executable, "run-multitests.py", "-t", f"exec:{script}", "-t", f"exec:{script}",
             "-r", str(out / "results"), *[f"multi_bluetooth/{n}.py" for n in todo]],
            cwd=tree, env=env, capture_output=True, text=True, timeout=TIMEOUT_S, check=False)
    got: dict[str, str] = {}
    detail: dict[str, list[str]] = {}
    current = None
    for line in proc.stdout.splitlines():
        m = _LINE.match(line)
        if m:
            current = m.group(1)
            got[current] = m.group(2).lower()
            detail[current] = []
        elif current is not None and got.get(current) == "fail":
            detail[current].append(line)
    return got, detail, f"exited {proc.returncode}\n{proc.stdout}{proc.stderr}"


def table(results: list[Result]) -> str:
    rows = ["| upstream test | result | why |", "|---|---|---|"]
    for r in results:
        why = r.why if r.ok else f"expected {r.want}, got {r.got}"
        why = why or "passes with the upstream .exp"
        if r.rerun:
            why += " (run a second time: an instance crashed or timed out in the first)"
        rows.append(f"| `{r.test}` | {r.got} | {why} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "conformance")
    ap.add_argument("tests", nargs="*", help="upstream test names (default: all)")
    args = ap.parse_args(argv)
    results = run(args.tests or None, args.out)
    text = table(results)
    (args.out / "report.md").write_text(text + "\n")
    print(text)
    for r in results:
        if not r.ok and r.detail:
            print(f"\n{r.test}:\n{r.detail}")
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
