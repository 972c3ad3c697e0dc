"""Hardware-in-loop rig: the flashed firmware in the real MicroPython unix port, in
lockstep with the emulated world (plant, armband, button, faults).

The firmware's emulated board blocks in every `sleep_until` on one sync over a pipe;
the rig advances the plant to the requested wake time (stopping at scripted events on
the way), hands over the notifications the armband sent meanwhile with their own
timestamps, the newest HX711 conversion, encoder count and button, and replies. The
virtual clock therefore only moves when the firmware waits, so runs are deterministic
and as fast as the two processes can exchange messages.
"""

from __future__ import annotations

import os
import re
import select
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.emg_source import Replay
from hil.plant import Plant
from host.firmware import use_firmware

use_firmware()
from core import telemetry  # noqa: E402

MICROPYTHON = Path(sys.executable).parent / "micropython"
SYNC = struct.Struct("<BQhBBH")
REPLY = struct.Struct("<BQiBBiH")
NOTIF = struct.Struct("<QBB")
MASK = 0x3FFFFFFF
HEAPS = {"esp32s3": "192K", "esp32": "96K"}


class RigError(RuntimeError):
    pass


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

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    def lines(self, word: str) -> list[str]:
        return [ln for ln in self.console if word in ln]


TEL_FIELDS = ["t_us", "frame", "p_open", "p_open2", "command", "mode", "faults", "x", "force",
              "duty"]
TRACE_FIELDS = ["t_us", "x_mm", "hand_mm", "tension_n", "duty", "led"]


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
    myo_connect_s: float = 0.3  # armband link up this long after the firmware asks
    myo_online: bool = True
    injected: list[tuple[int, int, bytes]] = field(default_factory=list)

    def inject(self, t_s: float, char: int, payload: bytes) -> None:
        """An extra notification from the armband at t_s (corrupt ones, for tests)."""
        self.injected.append((round(t_s * 1e6), char, payload))
        self.injected.sort(key=lambda n: n[0])

    def at(self, t_s: float, fn: Callable[[Rig], None]) -> None:
        """Run fn(rig) when the virtual clock reaches t_s."""
        self.events.append((round(t_s * 1e6), fn))
        self.events.sort(key=lambda e: e[0])

    def run(self, duration_s: float) -> RunResult:
        heap = self.heap or HEAPS[self.profile]
        fw_rx, rig_tx = os.pipe()  # rig -> firmware replies
        rig_rx, fw_tx = os.pipe()  # firmware -> rig syncs
        env = dict(os.environ, ORTHO_EMU_RX=str(fw_rx), ORTHO_EMU_TX=str(fw_tx),
                   ORTHO_PROFILE=self.profile)
        env.pop("MICROPYPATH", None)
        proc = subprocess.Popen(
            [str(MICROPYTHON), "-X", f"heapsize={heap}", "main.py"],
            cwd=self.flash, env=env, pass_fds=(fw_rx, fw_tx),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
        os.close(fw_rx)
        os.close(fw_tx)
        console: list[str] = []
        reader = threading.Thread(target=_pump, args=(proc.stdout, console), daemon=True)
        reader.start()
        end_us = round(duration_s * 1e6)
        wall0 = time.perf_counter()
        tel: list[tuple] = []
        trace: list[tuple] = []
        conversions: list[tuple] = []
        syncs = 0
        stream_start: int | None = None
        try:
            while True:
                head = _read(rig_rx, SYNC.size, self.stall_timeout_s, proc, console)
                if head is None:
                    break
                tag, t_wake, duty, led, myo_mode, n_tel = SYNC.unpack(head)
                if tag != 0x53:
                    raise RigError(f"firmware link out of step (tag {tag:#x})")
                now = self.plant.t_us
                for _ in range(n_tel):
                    n = _read(rig_rx, 1, self.stall_timeout_s, proc, console)[0]
                    rec = telemetry.unpack(_read(rig_rx, n, self.stall_timeout_s, proc, console))
                    tel.append((now - ((now - rec[0]) & MASK),) + rec[1:])
                syncs += 1
                if now >= end_us:
                    break
                t_wake = min(max(t_wake, now), end_us)
                self.plant.set_duty(duty)
                self._advance(t_wake)
                trace.append((t_wake, self.plant.x_mm, self.plant.hand_mm,
                              self.plant.tension_n, duty, led))
                notifs: list[tuple[int, int, bytes]] = []
                if myo_mode and self.replay is not None:
                    if stream_start is None:
                        stream_start = t_wake + round(self.myo_connect_s * 1e6)
                        self.replay.start(stream_start, myo_mode)
                    notifs = self.replay.due(t_wake)
                    if not self.myo_online:
                        notifs = []
                if myo_mode:
                    while self.injected and self.injected[0][0] <= t_wake:
                        notifs.append(self.injected.pop(0))
                    notifs.sort(key=lambda n: n[0])
                conv = self.plant.poll_conversion()
                if conv is not None:
                    conversions.append((self._last_conversion_us(), t_wake, conv))
                flags = (1 if conv is not None else 0) | (2 if self.plant.loadcell_silent else 0)
                out = [REPLY.pack(0x52, t_wake, self.plant.encoder_counts(),
                                  1 if self.plant.button else 0, flags, conv or 0, len(notifs))]
                for t_n, char, payload in notifs:
                    out.append(NOTIF.pack(t_n, char, len(payload)))
                    out.append(payload)
                os.write(rig_tx, b"".join(out))
        finally:
            os.close(rig_tx)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            reader.join(timeout=5)
            os.close(rig_rx)
        wall = time.perf_counter() - wall0
        result = RunResult(
            console=console,
            telemetry=_structured(tel, TEL_FIELDS),
            trace=_structured(trace, TRACE_FIELDS),
            conversions=_structured(conversions, ["t_us", "delivered_us", "counts"]),
            sim_s=self.plant.t_us / 1e6, wall_s=wall, returncode=proc.returncode, syncs=syncs,
        )
        stop = result.lines(" STOP ")
        if stop:
            m = re.search(r"heap_peak=(\d+) heap_hw=(\d+)", stop[-1])
            if m:
                result.heap_peak, result.heap_hw = int(m.group(1)), int(m.group(2))
        return result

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


def _structured(rows: list[tuple], names: list[str]) -> np.ndarray:
    dtype = [(n, "f8") for n in names]
    return np.array([tuple(r) for r in rows], dtype=dtype) if rows else np.zeros(0, dtype)


def _pump(stream, sink: list[str]) -> None:
    for raw in iter(stream.readline, b""):
        sink.append(raw.decode(errors="replace").rstrip("\n"))


def _read(fd: int, n: int, timeout: float, proc: subprocess.Popen, console: list[str]):
    buf = b""
    while len(buf) < n:
        ready, _, _ = select.select([fd], [], [], timeout)
        if not ready:
            proc.kill()
            raise RigError("firmware stopped answering; console tail:\n" + "\n".join(console[-20:]))
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            if buf:
                raise RigError("firmware link closed mid-message")
            time.sleep(0.05)
            raise RigError(f"firmware exited (rc={proc.poll()}); console tail:\n"
                           + "\n".join(console[-20:]))
        buf += chunk
    return buf
