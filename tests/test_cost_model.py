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
    # and 2 us of C: ~20 us measured, 3 plain calls. The emulation of ticks_us (the
    # pending radio events, the clock's arithmetic) charged at 62x was 150 us a call, 23
    # plain calls, 2 ms of every step. Ratios: the host's load moves both alike.
    assert per < 8 * ref, (per, ref)
    assert per > ref, (per, ref)  # and the call itself is still charged


NATIVE = """
import micropython
@micropython.viper
def native(n: int) -> int:  # machine code: no look at the clock in its loop
    s = 0
    i = 0
    while i < n:
        s += i ^ (s >> 3)
        i += 1
    return s
"""

GUARD = NATIVE + """
import emutime
def loop(n):
    a = emutime.thread_cpu_us()
    i = 0
    while i < n:  # bytecode, branching all the time: the firmware's kind of work
        i += 1
    return emutime.thread_cpu_us() - a
def run():
    c = loop(400000)
    a = emutime.thread_cpu_us()
    native(4000000)  # no look at the clock for ms: what a host stall looks like
    b = emutime.thread_cpu_us()
    return b - a, c
plain = run()
emutime.guard(32)
loop(100000)  # the guard learns the ordinary gaps
guarded = run()
gaps = emutime.gaps()
print("plain=%d,%d guarded=%d,%d stalls=%d short=%d" % (
    plain + guarded + emutime.stalls()[:1] + (sum(gaps[:4]) * 1000 // sum(gaps),)))
"""


def test_the_stall_guard_leaves_out_a_gap_without_a_look_never_bytecode():
    """The host holds the interpreter's thread for 50 us to tens of ms while it counts as
    running (emutime.c); once armed, the guard charges a gap of over 32 us between two
    looks at the clock what an ordinary gap costs. Shown with a long native call standing
    for the stall: charged in full before, a few us once armed; a loop of bytecode as long is
    charged either way, its gaps all short."""
    proc = subprocess.run([str(MICROPYTHON), "-c", GUARD], capture_output=True, text=True,
                          timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    f = {k: [int(x) for x in v.split(",")] for k, v in
         (w.split("=") for w in proc.stdout.split())}
    (c_plain, loop_plain), (c_guard, loop_guard) = f["plain"], f["guarded"]
    assert c_plain > 3000, f  # the native call is long enough to test with
    assert 0 < c_guard < 32, f  # left out but for an ordinary gap's worth: never free
    assert f["stalls"][0] >= 1, f
    assert loop_plain > 3000 and loop_guard > loop_plain / 2, f  # bytecode: charged
    assert f["short"][0] >= 990, f  # per mille of the gaps under 32 us


LEAK = """
import emutime
from boards import emu
b = emu.Board()
b.wdt_start(1000)
def boom():
    raise MemoryError("in the handler")
orig = b._poll_pending
b._poll_pending = boom
try:
    b.ticks_us()
except MemoryError:
    pass
b._poll_pending = orig
t0 = b.ticks_us()
c0 = emutime.thread_cpu_us()
i = 0
while i < 200000:
    i += 1
host = emutime.thread_cpu_us() - c0
d = b._suspend()
b._resume(d)
print("depth=%d host_us=%d emulated_us=%d" % (b._depth, host, b.ticks_us() - t0))
"""


def _board_script(code: str) -> dict[str, str]:
    env = dict(os.environ, MICROPYPATH=str(ROOT / "firmware"), ORTHO_EMU_RX="0",
               ORTHO_EMU_TX="1", ORTHO_COST_FACTOR=repr(FACTOR))
    proc = subprocess.run([str(MICROPYTHON), "-c", code], env=env, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return dict(w.split("=") for w in proc.stdout.split())


def test_a_span_an_exception_left_does_not_hide_the_steps_work():
    """REVIEW s17 F2b: an exception inside a board call (an IRQ handler's, delivered there)
    left the span open, and the next event's suspend took the firmware's bytecode in
    between off the clock (11 ms here, ~700 ms on the device, charged 0)."""
    f = _board_script(LEAK)
    assert f["depth"] == "0", f
    assert int(f["emulated_us"]) >= 0.5 * FACTOR * int(f["host_us"]), f


LONG = NATIVE + """
from boards import emu
b = emu.Board()
b.wdt_start(1000)
t0 = b.ticks_us()
native(3000000)
print("emulated_us=%d stalls=%d" % (b.ticks_us() - t0, b._cpu.stalls()[0]))
"""


def test_a_long_native_call_is_never_free_and_counted():
    """REVIEW s17 F2a: the guard took a native routine longer than its threshold (no VM
    branch) off the clock entirely. Charged an ordinary gap's worth, or the threshold
    before the guard has seen any, never nothing; and counted: the soak fails when such
    gaps recur (hil/soak.py, STALLS_PER_STEP_MAX)."""
    f = _board_script(LONG)
    assert int(f["emulated_us"]) > 0, f
    assert int(f["stalls"]) >= 1, f
