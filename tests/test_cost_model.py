"""The cost model charges the firmware's bytecode, not the emulator's (issue 9).

The emulated board's methods and the emulated `bluetooth` module are Python standing for
the device's C (a PWM register, NimBLE). Charged at the bytecode factor they made each
control step about a millisecond longer than the device's (measured: 15 us of the
~80 us a step costs here, times 62) and pushed the step's tail over the period in
`make soak`. Each board call is now timed and charged the device's estimate instead."""

from __future__ import annotations

import os
import subprocess

from tests.mpcases import MICROPYTHON, ROOT

FACTOR = 62.0
CALLS = 20000

# In the board's own process: what one board call moves the emulated clock, and what a
# plain method call costs at the same factor (the firmware's side of a call, which stays
# charged). The median of five runs each, against the host's noise.
SCRIPT = """
import emutime
from boards import emu
b = emu.Board()
class R:
    def nop(self):
        return 0
r = R()
per, ref = [], []
for _ in range(5):
    t0 = b.ticks_us()
    for _ in range(N):
        b.ticks_us()
    per.append((b.ticks_us() - t0) / N)
    c0 = emutime.thread_cpu_us()
    for _ in range(N):
        r.nop()
    ref.append((emutime.thread_cpu_us() - c0) * F / N)
per.sort()
ref.sort()
print("per=" + str(per[2]) + " ref=" + str(ref[2]))
"""


def _measure(**env: str) -> tuple[float, float]:
    full = dict(os.environ, MICROPYPATH=str(ROOT / "firmware"), ORTHO_EMU_RX="0",
                ORTHO_EMU_TX="1", ORTHO_COST_FACTOR=repr(FACTOR), **env)
    code = f"N = {CALLS}\nF = {FACTOR!r}\n" + SCRIPT
    proc = subprocess.run([str(MICROPYTHON), "-c", code], env=full, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    fields = dict(w.split("=") for w in proc.stdout.split())
    return float(fields["per"]), float(fields["ref"])


def test_a_board_call_costs_the_device_estimate_not_its_emulation_times_the_factor():
    per, ref = _measure()
    # the device: a Python method (about `ref` for the call, a few bytecodes of its body)
    # and 2 us of C: ~20 us measured. The emulation of ticks_us (the pending radio events,
    # the clock's arithmetic) charged at 62x was 150 us a call, 2 ms of every step.
    assert per < 50.0, (per, ref)
    assert per > ref, (per, ref)  # and the call itself is still charged
