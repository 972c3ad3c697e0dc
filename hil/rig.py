"""Hardware-in-loop rig: the flashed firmware in the real MicroPython unix port, in
lockstep with the emulated world (plant, armband, button, faults).

The firmware's emulated board blocks in every `sleep_until` on one sync over a pipe;
the rig advances the plant to the requested wake time (applying each motor and clutch
command at the instant the firmware gave it, stopping at scripted events on the way),
hands over the radio events of the coming period with their own timestamps (the board
delivers each when its clock passes it, in the middle of a step if need be), the newest
HX711 conversion, encoder count, button, USB FIFO room and injected faults, and replies.

Time. With `cost_factor` 0 (the default) the firmware's computation takes no virtual
time: runs are deterministic and as fast as the two processes can exchange messages.
With a cost factor (hil/cost.py) every step costs the CPU time the interpreter spent on
it times the factor, so overruns, garbage-collection pauses and hangs show.

Watchdog. The board reports when the firmware last fed its watchdog and its timeout;
a step that runs past the deadline, a firmware that hangs (`Rig.hang`, or no sync for
`stall_timeout_s` of wall time with the watchdog armed) or sleeps past it is reset there:
the process is killed, the pins reset (motor off, clutch open) and it boots again
`reset_boot_s` later with the reset cause "watchdog".

Power cuts (`Rig.power_cut`): at the cut the firmware process is killed (SIGKILL, no
clean shutdown: what it had not written is lost, as on a board), the plant runs on alone
with the motor unpowered and the armband loses its central; after the gap the firmware
boots again from the same flash folder. Its clock and its encoder count start at 0
again, like a board's ticks and PCNT counter after power-on (the plant keeps the tendon
where it was): the plant time of each power-on is in `RunResult.boots`.
"""

from __future__ import annotations

import binascii
import bisect
import fcntl
import heapq
import os
import re
import select
import shutil
import struct
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen import unixport
from hil.ble_host import EmulatedHostAdapter
from hil.emg_source import Replay
from hil.myo import EmulatedMyo
from hil.plant import Plant
from hil.serial_port import SerialPort
from host.firmware import use_firmware

use_firmware()
from core import frames, link, telemetry  # noqa: E402

RESET_EXIT = 75  # boards/emu.RESET_EXIT: the firmware called its reset
MICROPYTHON = unixport.select().path  # the device's v1.28.0, 32-bit, firmware frozen in
# What the esp32 port does at power-on with a frozen boot.py and main.py: runs them (never
# the flash's files of the same name) with its default sys.path, ['', '.frozen', '/lib'],
# '' being the flash's root. Here '' is a view of the flash without its own boot/main
# (Rig._rom_view): the two are found frozen, and everything else as the board would.
BOOT = "import sys\nsys.path[:] = [{root!r}, '.frozen', {lib!r}]\nimport boot\nimport main\n"
ENTRY_FILES = ("boot.py", "main.py", "boot.mpy", "main.mpy")
SYNC = struct.Struct("<BIIhBBIHBH")  # firmware/boards/emu.py _SYNC_FMT
ACT = struct.Struct("<IhB")
REPLY = struct.Struct("<BIiBBiHBH")
EVENT = struct.Struct("<IBH")
REQ = struct.Struct("<BH")
U16 = struct.Struct("<H")
MASK = 0x3FFFFFFF
HEAPS = {"esp32s3": "192K", "esp32": "96K"}
OFF_STEP_US = 10_000  # plant steps while the board is unpowered
LOOKAHEAD_US = 7_500  # radio events sent ahead: one connection interval, so nothing the
# firmware asks for in the coming step can be answered inside the window already sent
F_HANG, F_ENCODER_IO, F_CONSOLE_MEM = 1, 2, 4  # reply fault bits (firmware/boards/emu.py)
NO_HOST_ROOM = 0xFFFF  # nobody has the port open: writes go nowhere, never fill
PACE_LAG_S = 0.02  # with max_speed: how far behind the pace the rig may catch up


class RigError(RuntimeError):
    pass


@dataclass
class Boot:
    """One power-on of the firmware within a run."""
    t0_us: int  # plant time of the power-on: the firmware's clock reads 0 here
    console_start: int  # index of its first line in RunResult.console
    returncode: int | None = None  # -9: killed by a power cut or the watchdog
    encoder0: int = 0  # plant encoder count at power-on: the board's counter starts at 0
    cause: str = "power-on"  # why it booted: "power-on" or "watchdog"
    ended: str = ""  # how it ended: "", "power cut", "watchdog"


@dataclass
class RunResult:
    console: list[str]
    telemetry: np.ndarray  # structured: t_us (unwrapped) + the telemetry fields
    trace: np.ndarray  # per sync: t_us, x_mm, hand_mm, tension_n, duty, led
    conversions: np.ndarray  # HX711: conversion time, time handed to the board, counts
    sim_s: float
    wall_s: float
    returncode: int | None
    heap_peak: int | None = None
    heap_hw: int | None = None  # allocated incl. garbage just before a collection
    syncs: int = 0
    messages: list[tuple[float, int, bytes]] = field(default_factory=list)
    boots: list[Boot] = field(default_factory=list)
    worst_step_us: int = 0  # longest computation between a reply and the next sync (boot
    # excluded): a control step with everything the loop does after it (log, collection)
    overruns: int = 0  # syncs whose computation ended after the wake time they asked for
    resets: list[tuple[int, str]] = field(default_factory=list)  # (plant us, why)
    flash: Path = Path(".")  # the flash folder the firmware ran from (events.log there)
    work_ms: dict[int, int] = field(default_factory=dict)  # whole ms of work -> syncs

    def work_percentile(self, q: float) -> int:
        """The q-th percentile (0..100) of the computation between syncs, in whole ms."""
        total = sum(self.work_ms.values())
        if not total:
            return 0
        seen = 0
        for ms in sorted(self.work_ms):
            seen += self.work_ms[ms]
            if seen >= q / 100 * total:
                return ms
        return max(self.work_ms)

    def boot_console(self, i: int) -> list[str]:
        """Console lines of the i-th power-on (times in that boot's own clock)."""
        end = self.boots[i + 1].console_start if i + 1 < len(self.boots) else None
        return self.console[self.boots[i].console_start:end]

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    def lines(self, word: str) -> list[str]:
        return [ln for ln in self.console if word in ln]


TEL_FIELDS = ["t_us", "frame", "p_open", "p_open2", "command", "mode", "faults", "x", "force",
              "duty", "rejects", "corrupt"] + [f"e{i}" for i in range(8)] + ["sent_us"]
# e0..e7: the frame's features; sent_us: when the record left the device
TRACE_FIELDS = ["t_us", "x_mm", "hand_mm", "tension_n", "duty", "led", "clutch"]


@dataclass
class Rig:
    flash: Path
    plant: Plant
    replay: Replay | None = None
    profile: str = "esp32s3"
    heap: str | None = None
    stall_timeout_s: float = 20.0
    events: list[tuple[int, Callable[[Rig], None]]] = field(default_factory=list)
    effort: Callable[[int], tuple[float, float]] | None = None
    myo: EmulatedMyo | None = None
    serial: SerialPort | None = None
    host_radio: EmulatedHostAdapter = field(default_factory=EmulatedHostAdapter)
    device_id: str = "e0e0e0e0e0e00001"
    max_speed: float | None = None  # cap on virtual / wall time, for interactive hosts
    cuts: list[tuple[int, int]] = field(default_factory=list)  # power_cut: (at, off) us
    micropython: Path = MICROPYTHON  # another interpreter: its image must match (frozen or not)
    frozen: bool | None = None  # the interpreter has the firmware frozen in (None: ask
    # codegen.unixport for MICROPYTHON; another interpreter: False unless said)
    boot_fault: str = ""  # a test's: Board() raises this at every boot (ORTHO_BOOT_FAULT)
    wdt_stops_s: float | None = None  # a test's: feeds after this (s from power-on) are lost
    flash_erase_ms: float | None = None  # a sector erase's time (None: the board's typical
    # 45 ms; a worn NOR chip at its datasheet's maximum takes up to 400 ms)
    cost_factor: float = 0.0  # virtual us per CPU us of the interpreter (hil/cost.py)
    reset_boot_s: float = 0.5  # a watchdog reset to main.py running again
    faults: int = 0  # F_* bits in every reply from now on (Rig.inject)
    notify_credit: int = 12  # BLE notifications the stack can queue per period (NimBLE
    # mbufs); fewer and gatts_notify fails with ENOMEM, as real stacks do under load
    keep: bool = True  # record the trace, telemetry and conversions (False: a long soak
    # keeps only the console and the counters)
    stopping: bool = field(default=False, init=False)  # stop(): end at the next sync
    _views: list[Path] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.frozen is None:
            self.frozen = (unixport.select().frozen if Path(self.micropython) == MICROPYTHON
                           else False)
        if self.myo is None:
            self.myo = EmulatedMyo(self.replay)
        if self.serial is None:
            self.serial = SerialPort(pty=False)

    def _rom_view(self) -> Path:
        """The flash's root as the board's import system sees it at power-on: every entry,
        live (symlinks), except the boot.py and main.py the port never imports from it."""
        view = Path(tempfile.mkdtemp(prefix="orthosis-root-"))
        self._views.append(view)
        for item in Path(self.flash).iterdir():
            if item.name not in ENTRY_FILES:
                (view / item.name).symlink_to(item.resolve())
        return view

    def at(self, t_s: float, fn: Callable[[Rig], None]) -> None:
        """Run fn(rig) when the virtual clock reaches t_s."""
        bisect.insort(self.events, (round(t_s * 1e6), fn), key=lambda e: e[0])  # stable

    def power_cut(self, at_s: float, off_s: float) -> None:
        """Cut the board's power at virtual time at_s and restore it off_s later."""
        self.cuts.append((round(at_s * 1e6), round(off_s * 1e6)))
        self.cuts.sort()

    def stop(self) -> None:
        """End the run at the next sync (from another thread: a host that is done)."""
        self.stopping = True

    def inject(self, bits: int, on: bool = True) -> None:
        """Board-level faults from the next reply on: F_HANG (the firmware stops in a
        driver), F_ENCODER_IO (encoder reads raise), F_CONSOLE_MEM (logging raises)."""
        self.faults = self.faults | bits if on else self.faults & ~bits

    def run(self, duration_s: float) -> RunResult:
        # lockstep: the rig and the firmware never run at once, and a pipe write that wakes
        # the other on a second CPU costs ~40 us in this VM (an IPI), more than a step's
        # work; on one CPU it is a switch (make replay on an idle machine: 43-46x real
        # time unpinned, 69-78x pinned). The board's clock is its CPU time, so this changes
        # only the wall time. Rigs at once claim a CPU each; a paced run stays free to move.
        pinned = None if self.max_speed else _pin_to_a_free_cpu()
        try:
            return self._run(duration_s)
        finally:
            if pinned is not None:
                os.sched_setaffinity(0, pinned[0])
                os.close(pinned[1])  # the CPU's claim

    def _run(self, duration_s: float) -> RunResult:
        heap = self.heap or HEAPS[self.profile]
        console: list[str] = []
        power: _Power | None = self._power_on(heap, console, 0)  # as before: plant clock
        boots = [power.boot]
        end_us = round(duration_s * 1e6)
        wall0 = pace0 = time.perf_counter()  # pace0: wall time of virtual 0 (max_speed)
        trace: list[tuple] = []
        conversions: list[tuple] = []
        tap = Tap()
        syncs = 0
        worst = overruns = 0
        work: dict[int, int] = {}  # ms of computation per sync -> syncs
        resets: list[tuple[int, str]] = []
        myo = self.myo
        assert myo is not None and self.serial is not None
        act = (0, 0)  # duty, clutch in force
        t_ref = 0  # plant time of the last reply (the board's clock base)
        wdt: tuple[int, int] | None = None  # (last feed, timeout) in plant us
        fed_w = -1  # the board's tick of that feed

        def unwrap(w: int) -> int:
            assert power is not None
            return t_ref + _diff(w, (t_ref - power.boot.t0_us) & MASK)

        def off(at: int, back: int, why: str) -> _Power | None:
            nonlocal power, wdt, act
            assert power is not None
            power.boot.ended = why
            at = max(at, self.plant.t_us)
            if why == "watchdog":
                resets.append((at, why))
            power = self._off(power, act, at, back, trace, heap, console, end_us, why)
            act = (0, 0)
            wdt = None
            if power is not None:
                boots.append(power.boot)
            return power

        try:
            while True:
                if power.hung:  # it will never sync again: the watchdog, or nothing
                    if self.stopping:
                        break
                    deadline = end_us if wdt is None else min(sum(wdt), end_us)
                    self._apply(act, deadline, trace)
                    if wdt is None or deadline >= end_us:
                        break
                    if off(deadline, deadline + round(self.reset_boot_s * 1e6),
                           "watchdog") is None:
                        break
                    t_ref = self.plant.t_us
                    continue
                try:
                    sync = self._read_sync(power, console, wdt is not None)
                except _Hung:
                    power.hung = True
                    continue
                except _Reset:  # machine.reset(): dark, pins floating, then boots again
                    at = self.plant.t_us
                    resets.append((at, "reset"))
                    if off(at, at + round(self.reset_boot_s * 1e6), "reset") is None:
                        break
                    t_ref = self.plant.t_us
                    continue
                (tag, w_wake, w_sent, duty, led, clutch, w_fed, wdt_ms, n_act,
                 n_req) = SYNC.unpack_from(sync)
                at = SYNC.size
                acts = [ACT.unpack_from(sync, at + ACT.size * i) for i in range(n_act)]
                at += ACT.size * n_act
                t_sent = max(unwrap(w_sent), t_ref)
                for _ in range(n_req):
                    op, n = REQ.unpack_from(sync, at)
                    at += REQ.size
                    peer = self.host_radio if op >= 11 else myo  # GATT server ops: the host
                    peer.request(t_sent, op, sync[at:at + n])
                    at += n
                (rx_room,) = U16.unpack_from(sync, at)  # the board's USB RX FIFO, free
                at += U16.size
                tx = sync[at + U16.size:]  # the rest: n_tx bytes of USB serial output
                t0 = power.boot.t0_us  # the firmware's clock counts from its power-on
                if tx:
                    if self.keep:
                        tap.feed(tx, t_sent, t0)
                    self.serial.device_wrote(tx)
                syncs += 1
                if power.synced:  # the first sync of a boot carries the boot itself
                    worst = max(worst, t_sent - t_ref)
                    ms = (t_sent - t_ref) // 1000
                    work[ms] = work.get(ms, 0) + 1
                power.synced = True
                if wdt_ms:
                    # the last feed in plant time: it moves only when the board fed again,
                    # so a loop that keeps syncing but stopped feeding still meets it
                    if wdt is None or w_fed != fed_w:
                        fed_w = w_fed
                        wdt = (unwrap(w_fed), wdt_ms * 1000)
                deadline = sum(wdt) if wdt is not None else None
                for w_a, d_a, c_a in acts:  # each command at the instant it was given
                    t_a = min(max(unwrap(w_a), t_ref), t_sent)
                    if deadline is not None and t_a > deadline:
                        break
                    self._apply(act, t_a, trace)
                    act = (d_a, c_a)
                act = (duty, clutch) if deadline is None or t_sent <= deadline else act
                if self.plant.t_us >= end_us or self.stopping:
                    break
                t_wake = unwrap(w_wake)
                if t_wake < t_sent:
                    overruns += 1
                t_wake = min(max(t_wake, t_sent), end_us)
                if deadline is not None and min(t_sent, t_wake) > deadline:
                    # the step, or the sleep after it, outlasted the watchdog
                    self._apply(act, deadline, trace)
                    if off(deadline, deadline + round(self.reset_boot_s * 1e6),
                           "watchdog") is None:
                        break
                    t_ref = self.plant.t_us
                    continue
                if self.cuts and self.cuts[0][0] <= t_wake:  # power_cut: off, plant alone, on
                    at, gap = self.cuts.pop(0)
                    at = max(at, self.plant.t_us)
                    self._apply(act, at, trace)
                    if off(at, at + gap, "power cut") is None:
                        break
                    t_ref = self.plant.t_us
                    continue
                self._apply(act, t_wake, trace, led)
                events = myo.events_until(t_wake + LOOKAHEAD_US)
                server_side = self.host_radio.events_until(t_wake)
                if server_side:  # both already in time order: merge only when both speak
                    events = list(heapq.merge(events, server_side, key=lambda e: e[0]))
                conv = self.plant.poll_conversion()
                if conv is not None and self.keep:
                    conversions.append((self._last_conversion_us(), t_wake, conv))
                flags = (1 if conv is not None else 0) | (2 if self.plant.loadcell_silent else 0)
                enc = self.plant.encoder_counts() - power.boot.encoder0
                out = [REPLY.pack(0x52, (t_wake - t0) & MASK, enc,
                                  1 if self.plant.button else 0, flags, conv or 0,
                                  min(self.serial.room(), NO_HOST_ROOM),
                                  self.faults | (self.notify_credit << 3 & 0xF8),
                                  len(events))]
                for t_e, code, payload in events:
                    out.append(EVENT.pack((max(t_e, t0) - t0) & MASK, code, len(payload)))
                    out.append(payload)
                rx = self.serial.host_wrote(rx_room)  # the rest waits in the host's write
                out.append(U16.pack(len(rx)))
                out.append(rx)
                os.write(power.tx, b"".join(out))
                t_ref = t_wake
                if self.faults & F_HANG:
                    power.hung = True
                if self.max_speed:
                    ahead = t_wake / 1e6 / self.max_speed - (time.perf_counter() - pace0)
                    if ahead > 0:
                        time.sleep(ahead)
                    elif ahead < -PACE_LAG_S:  # fell behind: go on at the cap from here,
                        pace0 -= ahead + PACE_LAG_S  # no catch-up burst a host cannot take
        finally:
            if power is not None:
                _power_off(power, kill=power.hung)
            self.serial.close()
            while self._views:
                shutil.rmtree(self._views.pop(), ignore_errors=True)
        wall = time.perf_counter() - wall0
        result = RunResult(
            console=console,
            telemetry=_structured(tap.telemetry, TEL_FIELDS),
            trace=_structured(trace, TRACE_FIELDS),
            conversions=_structured(conversions, ["t_us", "delivered_us", "counts"]),
            sim_s=self.plant.t_us / 1e6, wall_s=wall, returncode=boots[-1].returncode,
            syncs=syncs, messages=tap.messages, boots=boots, worst_step_us=worst,
            overruns=overruns, resets=resets, flash=self.flash, work_ms=work,
        )
        stop = result.lines(" STOP ")
        if stop:
            m = re.search(r"heap_peak=(\d+) heap_hw=(\d+)", stop[-1])
            if m:
                result.heap_peak, result.heap_hw = int(m.group(1)), int(m.group(2))
        return result

    def _apply(self, act: tuple[int, int], t: int, trace: list, led: int = 0,
               powered: bool = True) -> None:
        """Advance the plant to t under the actuators `act` (duty, clutch) and record it:
        a trace row holds the actuators in force up to its time."""
        if t <= self.plant.t_us:
            return
        self.plant.set_duty(act[0], powered)
        self.plant.set_clutch(bool(act[1]))
        self._advance(t)
        if self.keep:
            trace.append((self.plant.t_us, self.plant.x_mm, self.plant.hand_mm,
                          self.plant.tension_n, act[0], led, act[1]))

    def _read_sync(self, power: _Power, console: list[str], armed: bool = False) -> bytes:
        """One whole sync from the firmware; with the watchdog armed a long silence before
        it is a hang. The board sends a sync in one write (a few KB at most: one atomic pipe
        write), so this is one read, rarely more."""
        buf = b""
        while True:
            try:
                buf += _read_some(power.rx, self.stall_timeout_s, power.proc, console,
                                  partial=bool(buf))
            except RigError as e:
                if armed and not buf and "stopped answering" in str(e):
                    raise _Hung() from e
                raise
            end = _sync_end(buf)
            if end is not None and len(buf) >= end:
                if len(buf) > end:  # the board waits for each reply: nothing can follow
                    raise RigError("firmware link out of step (bytes after a sync)")
                return buf

    def _power_on(self, heap: str, console: list[str], t0_us: int,
                  cause: str = "power-on") -> _Power:
        fw_rx, rig_tx = os.pipe()  # rig -> firmware replies
        rig_rx, fw_tx = os.pipe()  # firmware -> rig syncs
        env = dict(os.environ, ORTHO_EMU_RX=str(fw_rx), ORTHO_EMU_TX=str(fw_tx),
                   ORTHO_PROFILE=self.profile, ORTHO_DEVICE_ID=self.device_id,
                   ORTHO_RESET_CAUSE=cause, ORTHO_COST_FACTOR=repr(self.cost_factor),
                   ORTHO_BUTTON="1" if self.plant.button else "0")
        env.pop("MICROPYPATH", None)
        env.pop("ORTHO_BOOT_FAULT", None)
        env.pop("ORTHO_WDT_STOPS_US", None)
        env.pop("ORTHO_FLASH_ERASE_US", None)
        if self.flash_erase_ms is not None:
            env["ORTHO_FLASH_ERASE_US"] = str(round(self.flash_erase_ms * 1000))
        if self.boot_fault:
            env["ORTHO_BOOT_FAULT"] = self.boot_fault
        if self.wdt_stops_s is not None:
            env["ORTHO_WDT_STOPS_US"] = str(round(self.wdt_stops_s * 1e6))
        # the port's boot: the frozen boot.py then main.py, found before any file of the
        # flash (pyexec_file_if_exists tries the frozen ones first); an image without the
        # firmware frozen in has it all on the flash, main.py included
        if self.frozen:
            view = self._rom_view()
            script = ["-c", BOOT.format(root=str(view), lib=str(view / "lib"))]
        else:
            script = ["main.py"]
        proc = subprocess.Popen(
            [str(self.micropython), "-X", f"heapsize={heap}", *script],
            cwd=self.flash, env=env, pass_fds=(fw_rx, fw_tx),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
        os.close(fw_rx)
        os.close(fw_tx)
        boot = Boot(t0_us, len(console), encoder0=self.plant.encoder_counts(), cause=cause)
        reader = threading.Thread(target=_pump, args=(proc.stdout, console), daemon=True)
        reader.start()
        return _Power(proc, rig_rx, rig_tx, reader, boot)

    def _off(self, power: _Power, act: tuple[int, int], at: int, back: int, trace: list,
             heap: str, console: list[str], end_us: int, why: str) -> _Power | None:
        """The board goes dark at `at` (a power cut, or the watchdog's reset): the firmware
        dies at once, the pins float to their reset state (motor off, the clutch's coil
        unpowered: open), the armband loses its central, the HX711 converts nothing; the
        plant runs on alone. Returns the firmware booted again at `back`, or None when the
        run ends first."""
        self._apply(act, at, trace)
        _power_off(power, kill=True)
        assert self.myo is not None
        self.myo.central_lost(at)
        back = min(back, end_us)
        t = at
        while t < back:
            t = min(t + OFF_STEP_US, back)
            self._apply((0, 0), t, trace, powered=False)
            self.myo.events_until(t)  # nobody listens
            self.host_radio.events_until(t)
            self.plant.poll_conversion()
        if back >= end_us:
            return None
        return self._power_on(heap, console, back,
                              "watchdog" if why == "watchdog" else "power-on")

    def _last_conversion_us(self) -> int:
        period = self.plant.params.hx_period_us
        return (self.plant.t_us // period) * period

    def _advance(self, t_wake: int) -> None:
        while self.events and self.events[0][0] <= t_wake:
            t_ev, fn = self.events.pop(0)
            self._effort_to(t_ev)
            fn(self)
        self._effort_to(t_wake)

    def _effort_to(self, t: int) -> None:
        if self.effort is not None:
            self.plant.set_effort(*self.effort(self.plant.t_us))
        self.plant.advance(max(t, self.plant.t_us))


class Tap:
    """A probe on the device's serial TX line: decodes the host-link frames it carries
    (the firmware's framing, core.frames: COBS-delimited, CRC-16/CCITT-FALSE) so the rig
    can score what the device said. Whole frames at a time, with bytes operations: the
    same frames, and the same ones dropped, as core.frames.Decoder fed byte by byte
    (tests/test_rig_tap.py), at a fraction of the cost."""

    def __init__(self) -> None:
        self._partial = b""  # after the last delimiter: a frame still arriving
        self.bad = 0  # frames dropped: CRC, COBS or size (core.frames.Decoder.bad)
        self.telemetry: list[tuple] = []
        self.messages: list[tuple[float, int, bytes]] = []

    def feed(self, data: bytes, now: int, t0: int = 0) -> None:
        pieces = (self._partial + data if self._partial else data).split(b"\x00")
        # what never ends cannot be kept whole: one byte past the limit marks it too long
        self._partial = pieces.pop()[:_WIRE_MAX + 1]
        for wire in pieces:
            if not wire:
                continue  # idle delimiters between frames
            body = unframe(wire)
            if body is None:
                self.bad += 1
                continue
            if len(body) < 2:
                continue
            typ = body[1]
            payload = body[2:]
            if typ == link.TELEMETRY:
                rec = telemetry.unpack(payload)
                self.telemetry.append((now - ((now - t0 - rec[0]) & MASK),) + rec[1:] + (now,))
            else:
                self.messages.append((now, typ, payload))


_WIRE_MAX = frames.MAX_WIRE + 1  # what core.frames.Decoder holds between delimiters


def unframe(wire: bytes) -> bytes | None:
    """The body of one frame's wire bytes (COBS, without the 0x00 delimiter), or None
    where core.frames.Decoder drops it: too long, bad COBS, empty, oversize, bad CRC."""
    n = len(wire)
    if n > _WIRE_MAX:
        return None
    # with codes below 0xFF (every frame up to MAX_BODY) COBS decodes in place: each code
    # byte after the first stands for the zero at its own position
    out = bytearray(wire[1:])
    r = wire[0] if n else 0
    while r < n:
        code = wire[r]
        if code == 0xFF or code == 0:
            return _unframe_long(wire)
        out[r - 1] = 0
        r += code
    if r > n or (n and wire[0] == 0xFF):
        return _unframe_long(wire)
    return _checked(out)


def _unframe_long(wire: bytes) -> bytes | None:
    """COBS decoding block by block (codes of 0xFF carry no zero)."""
    n = len(wire)
    out = bytearray()
    r = 0
    while r < n:
        code = wire[r]
        end = r + code
        if code == 0 or end > n:
            return None
        out += wire[r + 1:end]
        r = end
        if r < n and code < 0xFF:
            out.append(0)
    return _checked(out)


def _checked(out: bytearray) -> bytes | None:
    m = len(out) - 2
    if m < 1 or m > frames.MAX_BODY:
        return None
    if binascii.crc_hqx(out[:m], 0xFFFF) != out[m] | out[m + 1] << 8:
        return None
    return bytes(out[:m])


@dataclass
class _Power:
    """A powered board: the firmware process, its link pipes and console reader."""
    proc: subprocess.Popen
    rx: int
    tx: int
    reader: threading.Thread
    boot: Boot
    hung: bool = False  # stopped syncing for good (a hang): only a reset ends it
    synced: bool = False  # it has synced once: boot is over, control steps follow


class _Hung(Exception):
    pass


class _Reset(Exception):
    """The firmware reset the board (main.py's last resort, boards/emu.reset)."""


def _diff(a: int, b: int) -> int:
    """core.ticks.diff: a - b on the board's 2**30 tick circle."""
    return ((a - b + 0x20000000) & MASK) - 0x20000000


def _power_off(p: _Power, kill: bool) -> None:
    """kill: SIGKILL first (a power cut); else close the link, which the board takes for
    a clean power-off (it logs STOP)."""
    if kill:
        p.proc.kill()
    os.close(p.tx)
    try:
        p.proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.proc.kill()
        p.proc.wait()
    p.reader.join(timeout=5)
    os.close(p.rx)
    p.boot.returncode = p.proc.returncode


def _structured(rows: list[tuple], names: list[str]) -> np.ndarray:
    dtype = [(n, "f8") for n in names]
    return np.array([tuple(r) for r in rows], dtype=dtype) if rows else np.zeros(0, dtype)


def _pump(stream, sink: list[str]) -> None:
    for raw in iter(stream.readline, b""):
        sink.append(raw.decode(errors="replace").rstrip("\n"))


def _sync_end(buf: bytes) -> int | None:
    """The length of the sync at the start of buf (firmware/boards/emu.py _sync: head,
    actuator changes, radio requests, u16 rx_room, u16 n_tx, serial bytes), None while
    its fields are not all in yet."""
    if len(buf) < SYNC.size:
        return None
    if buf[0] != 0x53:
        raise RigError(f"firmware link out of step (tag {buf[0]:#x})")
    n_act = buf[SYNC.size - 3]
    (n_req,) = U16.unpack_from(buf, SYNC.size - 2)
    at = SYNC.size + ACT.size * n_act
    for _ in range(n_req):
        if len(buf) < at + REQ.size:
            return None
        at += REQ.size + U16.unpack_from(buf, at + 1)[0]
    at += U16.size  # u16 rx_room
    if len(buf) < at + U16.size:
        return None
    return at + U16.size + U16.unpack_from(buf, at)[0]


def _pin_to_a_free_cpu() -> tuple[set[int], int] | None:
    """Pin the calling thread (and the processes and threads it starts) to one CPU no
    other rig has claimed, the one it is on if it can; returns the mask it had, to
    restore, and the claim (a file descriptor holding a lock) to close after; None where
    every CPU is claimed or pinning cannot be done (the run goes on unpinned)."""
    try:
        mask = os.sched_getaffinity(0)
        with open("/proc/thread-self/stat") as f:  # field 39: the CPU it last ran on
            cpu = int(f.read().rsplit(")", 1)[1].split()[36])
    except (AttributeError, OSError, IndexError, ValueError):
        return None
    if len(mask) < 2:
        return None
    for c in sorted(mask, key=lambda c: c != cpu):
        try:  # another user's claim files: not ours to lock, so not pinned
            fd = os.open(os.path.join(tempfile.gettempdir(), f"orthosis-rig-cpu{c}.lock"),
                         os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.sched_setaffinity(0, {c})
        except OSError:
            os.close(fd)
            continue
        return mask, fd
    return None


def _read_some(fd: int, timeout: float, proc: subprocess.Popen, console: list[str],
               partial: bool) -> bytes:
    """What the firmware has written (at least one byte); partial: a sync is under way."""
    ready, _, _ = select.select([fd], [], [], timeout)
    if not ready:
        proc.kill()
        raise RigError("firmware stopped answering; console tail:\n" + "\n".join(console[-20:]))
    chunk = os.read(fd, 1 << 16)
    if not chunk:
        if partial:
            raise RigError("firmware link closed mid-message")
        time.sleep(0.05)
        try:
            rc = proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            rc = None
        if rc == RESET_EXIT:
            raise _Reset()
        raise RigError(f"firmware exited (rc={proc.poll()}); console tail:\n"
                       + "\n".join(console[-20:]))
    return chunk
