"""The guided training protocol (paper, Section IV-C and Table I), run by the host with the
device attached: it shows each cue with a countdown and a progress bar, commands the
tendon through the device at the right phases (retract while the subject keeps opening,
extend while the subject keeps closing), and writes a labelled session as it goes.

The clock is the device's: phases start and end on the timestamps of the EMG the device
streams, and each tendon command is sent ahead with the device tick it takes effect at,
so a slow host shifts nothing, and the same code runs against the emulator.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import queue
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from host.devlink import DeviceLink, Unreachable
from host.firmware import use_firmware
from host.session import SessionWriter

use_firmware()
from core import myo  # noqa: E402  (the firmware's own payload decoding)

TICKS = 1 << 30  # device ticks_us period
SAMPLE_US = 5_000  # 200 Hz raw: the two samples of a notification are 5 ms apart
REANCHOR_US = 60_000  # longer than any connection interval (7.5-50 ms) plus a burst


@dataclass(frozen=True)
class Phase:
    instruction: str  # "relax" | "open" | "close"
    seconds: float
    tendon: float | None = None  # tendon target to command when the phase starts
    note: str = ""  # what the screen says besides the cue


def table1(cycles: int = 2, scale: float = 1.0) -> tuple[Phase, ...]:
    """The protocol with the device: ~22.5 s a cycle, the paper's ~45 s for two."""
    one = (
        Phase("relax", 5.0 * scale, 0.0, "tendon extended"),
        Phase("open", 2.0 * scale, None, "try to open"),
        Phase("open", 2.5 * scale, 1.0, "keep opening: the glove opens your hand"),
        Phase("open", 2.0 * scale, None, "keep the hand open"),
        Phase("relax", 3.0 * scale, None, "relax, the glove holds the hand open"),
        Phase("close", 2.0 * scale, None, "try to close"),
        Phase("close", 2.5 * scale, 0.0, "keep closing: the glove lets go"),
        Phase("relax", 3.5 * scale, None, "relax"),
    )
    return one * cycles


def cues_only(cycles: int = 2, scale: float = 1.0) -> tuple[Phase, ...]:
    """Without the device operating: open / relax / close cues only."""
    one = (Phase("relax", 5.0 * scale), Phase("open", 5.0 * scale),
           Phase("relax", 5.0 * scale), Phase("close", 5.0 * scale))
    return one * cycles + (Phase("relax", 2.5 * scale),)


def phase_starts(phases: tuple[Phase, ...]) -> list[float]:
    """Each phase's start, in seconds from the protocol's start."""
    out, acc = [], 0.0
    for p in phases:
        out.append(acc)
        acc += p.seconds
    return out


def phase_at(starts: list[float], t: float) -> int:
    """Index of the phase running t seconds in (the first before it starts)."""
    return max(0, bisect.bisect_right(starts, t) - 1)


def text_screen(stream: Any = None) -> Callable[[str, str, float, float], None]:
    """Cue, countdown and progress bar on one terminal line, rewritten in place: cut to the
    terminal's width (a longer line would wrap and scroll on every update) and the rest of
    the line cleared (a shorter cue would leave the old text behind)."""
    import shutil

    stream = sys.stderr if stream is None else stream
    last = [""]
    tty = hasattr(stream, "isatty") and stream.isatty()

    def show(cue: str, note: str, seconds_left: float, progress: float) -> None:
        bar = "#" * int(progress * 20)
        line = f"{cue.upper():6s} {seconds_left:4.1f} s [{bar:20s}] {100 * progress:3.0f}%  {note}"
        width = shutil.get_terminal_size((80, 24)).columns - 1
        line = line[:width]
        if line == last[0]:
            return
        last[0] = line
        if tty:
            stream.write("\r" + line + "\x1b[K")
        elif (cue, note) != getattr(show, "_phase", None):  # a log, not a screen: a line
            show._phase = (cue, note)  # type: ignore[attr-defined]  # per phase
            stream.write(f"{cue.upper():6s} {seconds_left:4.1f} s  {note}\n")
        stream.flush()
    return show


class _Unwrap:
    def __init__(self) -> None:
        self._last: int | None = None
        self._base = 0

    def __call__(self, t: int) -> int:
        if self._last is not None and t < self._last - TICKS // 2:
            self._base += TICKS
        self._last = t
        return self._base + t


class Stopped(Exception):
    """The protocol was stopped before its end (the clinic page's Stop): nothing written."""


class Control:
    """What a clinic page may do to a protocol while it runs, from another thread.

    The unit of recording is a phase: a phase is kept whole or not at all. Pause takes
    effect at once (the tendon lets go, nothing is recorded while paused) and Resume
    starts the interrupted phase over after a lead; Redo drops what the current phase
    recorded so far and starts it over the same way; Stop ends the protocol, nothing
    written."""

    def __init__(self) -> None:
        self.paused = False
        self.redo = False
        self.stopped = False

    def pause(self) -> None:
        self.paused = True

    def resume(self) -> None:
        self.paused = False

    def redo_phase(self) -> None:
        self.redo = True

    def stop(self) -> None:
        self.stopped = True


@dataclass
class Progress:
    """What the screen shows, updated as the device's EMG arrives."""

    status: str = "waiting"  # waiting | lead | running | paused | done
    phase: int = -1  # index into the protocol's phases
    cue: str = "relax"
    note: str = ""
    seconds_left: float = 0.0
    progress: float = 0.0  # share of the protocol recorded
    redone: int = 0  # phases started over (redo, or pause and resume)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


SILENCE_S = 1.0  # no EMG from the device for this long mid-protocol: the device is lost
FIRST_EMG_S = 10.0  # the armband may still be connecting when the protocol is asked for
RESUME_LEAD_S = 2.0  # after a pause: the tendon back where the phase needs it, "get ready"


def target_before(phases: tuple[Phase, ...], k: int) -> float:
    """The tendon target in force when phase k starts (before its own command)."""
    for p in reversed(phases[:k]):
        if p.tendon is not None:
            return p.tendon
    return 0.0


class GuidedRecorder:
    """Runs `phases` on an attached device and records the session to `path`.

    The file appears only when the protocol completes: it is written beside `path` under
    a temporary name and renamed at the end; an interruption (Ctrl-C, Stop, a lost
    device) leaves nothing."""

    def __init__(self, dev: DeviceLink, phases: tuple[Phase, ...], path: Path,
                 meta: dict[str, Any], *, operate: bool = True,
                 screen: Callable[[str, str, float, float], None] | None = None,
                 lead_s: float = 1.0, start_tick: int | None = None, lease_s: float = 0.1,
                 control: Control | None = None):
        if not phases:
            raise ValueError("a protocol needs at least one phase")
        self.dev = dev
        self.phases = phases
        self.path = Path(path)
        self.meta = dict(meta)
        self.operate = operate
        self.screen = screen or (lambda *a: None)  # None: quiet (-q), nothing on screen
        self.lead_us = round(lead_s * 1e6)
        self.lease_s = lease_s  # KEEPALIVE period while the tendon is host-commanded
        # the device tick the protocol starts at; None: lead_s after the first EMG seen
        self.start_tick = start_tick
        self.control = control or Control()
        self.state = Progress()
        self.starts: list[int] = []
        self.rows = 0
        self._raw: queue.Queue[tuple[int, bytes]] = queue.Queue()
        self._x_mm = 0.0
        self._force_n = 0.0
        self._target = 0.0
        self._stroke = 20.0
        self._sent: set[int] = set()

    @property
    def duration_s(self) -> float:
        return sum(p.seconds for p in self.phases)

    def cue_at(self, t: int) -> str:
        """The cue the protocol shows at device tick t (unwrapped; relax outside it)."""
        if not self.starts or t < self.starts[0]:
            return "relax"
        k = bisect.bisect_right(self.starts, t) - 1
        if t >= self.starts[-1] + round(self.phases[-1].seconds * 1e6):
            return "relax"
        return self.phases[k].instruction

    def _on_telemetry(self, rec: tuple) -> None:
        self._x_mm = rec[7] / 100.0
        self._force_n = rec[8] / 10.0

    def _device_state(self) -> str:
        x, s = self._x_mm, self._stroke
        if self._target >= 0.5:
            return "retracted" if x >= s - 0.5 else "retracting"
        return "extended" if x <= 0.5 else "extending"

    def run(self, timeout_s: float | None = None) -> Path:
        """Record the protocol. The device is in host mode (operate, the tendon commanded
        and its lease held) or in monitor mode (cues only: it cannot actuate) for the
        recording, and back in the mode it had before afterwards, whatever happens."""
        dev = self.dev
        if dev.info is None:
            dev.wait_ready()
        previous = dev.mode()
        with contextlib.ExitStack() as stack:
            stack.callback(self._restore, previous)
            if self.operate:
                self._stroke = float(dev.config_get("stroke_mm"))  # type: ignore[arg-type]
                dev.set_mode("host")
                dev.tendon(0.0)
                stack.enter_context(dev.lease(self.lease_s))
            else:
                dev.set_mode("monitor")
            return self._record(timeout_s)

    def _restore(self, mode: str) -> None:
        dev = self.dev
        if dev.error is not None:
            return  # the device is gone: the error that says so goes on up, not this one
        if self.operate:
            dev.tendon(0.0)
        dev.set_mode(mode if mode != "?" else "button")

    def _record(self, timeout_s: float | None) -> Path:
        dev = self.dev
        chained = dev.on_telemetry  # a page's live view keeps its feed

        def on_telemetry(rec: tuple) -> None:
            self._on_telemetry(rec)
            if chained is not None:
                chained(rec)
        dev.on_telemetry = on_telemetry
        dev.on_raw = lambda t, payload: self._raw.put((t, payload))
        dev.config_set(stream_raw=True)
        meta = {**self.meta, "emg_mode": 3, "rate_hz": 200.0,
                "protocol": "table1" if self.operate else "cues"}
        if not self.operate:
            meta["device"] = "attached in monitor mode: classifying, never actuating"
        partial = self.path.with_name(f".{self.path.name}.partial-{os.getpid()}")
        partial.unlink(missing_ok=True)
        try:
            with SessionWriter(partial, meta) as w:
                self._loop(w, timeout_s)
            if self.path.exists():
                raise FileExistsError(f"{self.path}: appeared while recording; kept as it was")
            os.replace(partial, self.path)
        finally:
            dev.silence_s = None
            partial.unlink(missing_ok=True)
            dev.on_raw = None
            dev.on_telemetry = chained
            if dev.error is None:
                dev.config_set(stream_raw=False)
        self.state.status = "done"
        return self.path

    def _loop(self, w: SessionWriter, timeout_s: float | None) -> None:
        dev, ctl, st = self.dev, self.control, self.state
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        unwrap = _Unwrap()
        t0: int | None = None
        end = 0
        phase = -1
        shift = 0  # device us the protocol was pushed back by pauses: subtracted on writing
        sample_t: int | None = None
        held: list[tuple[int, list[int], str, str, float, float]] = []  # the current phase
        paused_in: int | None = None  # the phase a pause (or redo) interrupted
        heard = time.monotonic()
        while True:
            now = time.monotonic()
            if deadline is not None and now > deadline:
                raise TimeoutError(f"protocol did not finish in {timeout_s} s")
            dev.check_alive()
            if ctl.stopped:
                raise Stopped("protocol stopped; nothing written")
            silence = SILENCE_S if t0 is not None else FIRST_EMG_S
            if now - heard > silence:
                raise Unreachable(f"no EMG from the device for {silence:g} s (armband off or "
                                "out of range, or the device unplugged)")
            try:
                t_raw, payload = self._raw.get(timeout=0.1)
            except queue.Empty:
                continue
            heard = time.monotonic()
            t = unwrap(t_raw)
            if t0 is None:
                # it streams now: silent for SILENCE_S, the device is lost, even inside a
                # request (a tendon change, the lease's KEEPALIVE) waiting for its answer
                dev.silence_s = SILENCE_S
                if self.start_tick is None:
                    t0 = t + self.lead_us
                elif t > self.start_tick:
                    raise TimeoutError("the host joined after the protocol's start tick")
                else:
                    t0 = self.start_tick
                acc = t0
                for p in self.phases:
                    self.starts.append(acc)
                    acc += round(p.seconds * 1e6)
                end = acc
                self._schedule_next(-1)
            if paused_in is None and (ctl.paused or ctl.redo) and phase >= 0:
                paused_in, held = phase, []  # the interrupted phase is started over
                self._halt()
            if paused_in is not None:
                if ctl.paused:
                    st.status = "paused"
                    continue
                ctl.redo = False
                k = paused_in
                new_start = t + round(RESUME_LEAD_S * 1e6)
                d = new_start - self.starts[k]
                shift += d
                self.starts[k:] = [s + d for s in self.starts[k:]]
                end += d
                phase, paused_in, sample_t = k - 1, None, None
                st.redone += 1
                self._resume(k)
            if t >= end + SAMPLE_US:
                break
            first, second = [0] * 8, [0] * 8
            if myo.decode_raw(payload, len(payload), first, second):
                continue  # the device forwards only payloads it decoded
            # payloads arrive in bursts, one per BLE connection event: the samples
            # are the armband's 200 Hz, counted from the first; a lag beyond any
            # connection interval means payloads were lost: count from here again
            if sample_t is None or t - sample_t > REANCHOR_US:
                sample_t = t - SAMPLE_US
            for row in (first, second):
                ts = sample_t
                sample_t += SAMPLE_US
                if ts >= end:
                    continue
                if not held and phase + 1 < len(self.starts) and ts < self.starts[phase + 1]:
                    # the lead (at the start, after a resume): "get ready", the coming cue
                    self._show("lead", phase + 1, (self.starts[phase + 1] - ts) / 1e6,
                               t0, end, shift)
                    continue
                while phase + 1 < len(self.starts) and ts >= self.starts[phase + 1]:
                    if phase >= 0:
                        self._flush(w, held, shift)
                    held = []
                    phase += 1
                    self._enter(phase)
                p = self.phases[phase]
                left = (self.starts[phase] + p.seconds * 1e6 - ts) / 1e6
                self._show("running", phase, left, t0, end, shift, ts)
                held.append(self._row(ts, row, p.instruction))
        self._flush(w, held, shift)
        st.progress = 1.0

    def _show(self, status: str, k: int, left: float, t0: int, end: int, shift: int,
              ts: int | None = None) -> None:
        st, p = self.state, self.phases[k]
        done = 0.0 if ts is None else (ts - t0 - shift) / max(1, end - t0 - shift)
        st.status, st.phase, st.cue, st.note = status, k, p.instruction, p.note
        st.seconds_left, st.progress = left, max(0.0, min(1.0, done))
        if status == "running":
            self.screen(p.instruction, p.note, left, st.progress)

    def _row(self, ts: int, row: list[int], instruction: str
             ) -> tuple[int, list[int], str, str, float, float]:
        return (ts, row, instruction, self._device_state() if self.operate else "",
                self._x_mm, self._force_n)

    def _flush(self, w: SessionWriter, held: list, shift: int) -> None:
        """A whole phase into the file: its rows, on the protocol's own clock (pauses
        taken out, so the session reads as one continuous protocol)."""
        for ts, row, instruction, state, x, f in held:
            if self.operate:
                w.append((ts - shift) / 1e6, row, instruction, state, x, f)
            else:
                w.append((ts - shift) / 1e6, row, instruction)
            self.rows += 1

    def _halt(self) -> None:
        """A pause: the tendon lets go at once (an immediate target also drops the
        pending scheduled one on the device), and the schedule is redone on resume."""
        if self.operate:
            self.dev.tendon(0.0)
            self._target = 0.0
        self._sent.clear()

    def _resume(self, k: int) -> None:
        """Phase k starts over: the tendon where phase k expects it, the next change
        scheduled on the shifted clock."""
        if self.operate:
            before = target_before(self.phases, k)
            self.dev.tendon(before)
            self._target = before
        self._schedule_next(k - 1)

    def _enter(self, k: int) -> None:
        p = self.phases[k]
        if self.operate and p.tendon is not None:
            self._target = p.tendon  # the device switched at this phase's first tick
        self._schedule_next(k)

    def _schedule_next(self, k: int) -> None:
        """Send the next tendon change ahead, stamped with the tick it starts at (the
        device holds one pending change; changes are phases apart)."""
        if not self.operate:
            return
        for j in range(k + 1, len(self.phases)):
            if self.phases[j].tendon is not None:
                if j not in self._sent:
                    self._sent.add(j)
                    self.dev.tendon(self.phases[j].tendon, at_tick=self.starts[j] % TICKS)
                return


# ------------------------------------------------------------------ a check of the model


def check_phases(cycles: int = 3, scale: float = 1.0) -> tuple[Phase, ...]:
    """A short check of a deployed model: open and close cues, 4 s each (2 events a
    cycle under the paper's labels: open -> O, close -> C)."""
    one = (Phase("open", 4.0 * scale, None, "open your hand"),
           Phase("close", 4.0 * scale, None, "close your hand"))
    return (Phase("relax", 3.0 * scale, None, "relax"), *one * cycles,
            Phase("relax", 2.0 * scale, None, "relax"))


class CueCheck:
    """Cues on the device's clock while the device runs EMG control (classifying and
    actuating), each telemetry frame's command scored against the cue with the paper's
    metrics (host.evaluate.score: accuracy, correct events within 850 ms), live: the
    score so far after every phase. The device's mode is restored after."""

    def __init__(self, dev: DeviceLink, phases: tuple[Phase, ...] | None = None, *,
                 lead_s: float = 1.0, control: Control | None = None):
        self.dev = dev
        self.phases = phases or check_phases()
        self.lead_us = round(lead_s * 1e6)
        self.control = control or Control()
        self.state = Progress()
        self.score: dict[str, Any] | None = None
        self.frames: list[tuple[float, int, int, int]] = []  # t_s, command, label, p_open2
        self._tel: queue.Queue[tuple] = queue.Queue()

    @property
    def duration_s(self) -> float:
        return sum(p.seconds for p in self.phases)

    def run(self, timeout_s: float | None = None) -> dict[str, Any]:
        dev = self.dev
        previous = dev.mode()
        chained = dev.on_telemetry

        def on_telemetry(rec: tuple) -> None:
            self._tel.put(rec)
            if chained is not None:
                chained(rec)
        dev.on_telemetry = on_telemetry
        try:
            if previous != "emg":
                dev.set_mode("emg")
            self._loop(timeout_s)
        finally:
            dev.silence_s = None
            dev.on_telemetry = chained
            if dev.error is None and previous not in ("emg", "?"):
                dev.set_mode(previous)
        self.state.status = "done"
        assert self.score is not None
        return self.score

    def _loop(self, timeout_s: float | None) -> None:
        from host import evaluate as ev

        dev, st = self.dev, self.state
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        unwrap = _Unwrap()
        starts: list[int] = []
        end = 0
        phase = -1
        heard = time.monotonic()
        while True:
            now = time.monotonic()
            if deadline is not None and now > deadline:
                raise TimeoutError(f"the check did not finish in {timeout_s} s")
            dev.check_alive()
            if self.control.stopped:
                raise Stopped("check stopped")
            if now - heard > (SILENCE_S if starts else FIRST_EMG_S):
                raise Unreachable("no EMG frames from the device (armband off or out of range, "
                                "or the device unplugged)")
            try:
                rec = self._tel.get(timeout=0.1)
            except queue.Empty:
                continue
            heard = now
            t = unwrap(rec[0])
            if not starts:
                dev.silence_s = SILENCE_S  # it streams now (GuidedRecorder._loop)
                acc = t + self.lead_us
                for p in self.phases:
                    starts.append(acc)
                    acc += round(p.seconds * 1e6)
                end = acc
            if t >= end:
                break
            if t < starts[0]:
                st.status, st.phase, st.cue = "lead", 0, self.phases[0].instruction
                st.seconds_left = (starts[0] - t) / 1e6
                continue
            k = bisect.bisect_right(starts, t) - 1
            if k != phase and phase >= 0:
                self._score(ev)  # live: after every phase
            phase = k
            p = self.phases[k]
            st.status, st.phase, st.cue, st.note = "running", k, p.instruction, p.note
            st.seconds_left = (starts[k] + p.seconds * 1e6 - t) / 1e6
            st.progress = (t - starts[0]) / max(1, end - starts[0])
            label = 1 if p.instruction == "open" else 0  # Table I: relax and close are C
            command = rec[4] if rec[4] in (0, 1) else 0  # no command yet: the tendon rests
            self.frames.append(((t - starts[0]) / 1e6, command, label, rec[3]))
        self._score(ev)
        st.progress = 1.0

    def _score(self, ev: Any) -> None:
        import numpy as np

        if len(self.frames) < 2:
            return
        a = np.asarray(self.frames, dtype=float)
        s = ev.score(a[:, 1].astype(np.int8), a[:, 2].astype(np.int8), a[:, 0])
        self.score = {k: s[k] for k in ("accuracy", "n_events", "n_correct",
                                        "median_latency_s", "spurious_changes_per_min",
                                        "events")}
