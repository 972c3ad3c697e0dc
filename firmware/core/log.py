"""Event log: one line per event, queued in RAM, written to the console, the host link and
flash after the control step has commanded the motor.

Lines are `boot:t_ms LEVEL CODE text`: the boot count (core.app keeps it on flash) and a
non-wrapping uptime in ms with three decimals (core.clock), so records stay ordered
across reboots and tick wraps and can be matched to telemetry to the microsecond.
`event` never raises and never does I/O: a fault path can always log. `flush` writes at
most a few lines per control period (a flash append takes milliseconds on the device),
oldest first, to the console and the link at once and to flash when the caller allows
(not while its motor is driven: core.app); a queue that overflows counts what it lost and
says so in the next line.
When events.log reaches `max_bytes` it is renamed to events.old.log and a new one begun,
so logging never stops and the flash never fills. The append itself is the board's
(`board.append`: the emulator charges it what a flash write costs the device).

Events that can come in floods (corrupt packets) are logged with quiet=True: their
repeats within `quiet_ms` are counted, not queued, and the count goes with the next line
of that code, or once the window has passed with the last of them. Faults and state
changes are never held back.
"""
import os

from micropython import const

from core.config import _join

LOG_FILE = "events.log"
SECURITY_FILE = "security.log"  # auth failures, provisioning, maintenance, packages
QUEUE_MAX = const(48)


class EventLog:
    def __init__(self, board, max_bytes, clock, boot=0, quiet_ms=1000, name=LOG_FILE,
                 console=True):
        self._board = board
        self._console = console  # the security log stays on flash (LOG_FETCH reads it)
        self._path = _join(board.ROOT, name)
        self._old = _join(board.ROOT, name.replace(".log", ".old.log"))
        self._max = max_bytes
        self._clock = clock
        self.boot = boot
        self._quiet = quiet_ms
        self._last = {}
        self._held = {}
        self._queue = []
        self._unsaved = []  # out on the console and the link, waiting for the flash
        self.lost = 0  # lines dropped from a full queue (or formatting that failed)
        self.written = 0
        self.flash_errors = 0
        self.tap = None  # also hand each line to this (the host link), if set

    def event(self, level, code, text, now=None, quiet=False):
        try:
            clock = self._clock
            s, us = clock.at(clock.t if now is None else now)
            ms = s * 1000 + us // 1000
            if quiet:
                last = self._last.get(code)
                if last is not None and ms - last < self._quiet:
                    held = self._held.get(code)
                    if held is None:
                        self._held[code] = [1, level, text]
                    else:
                        held[0] += 1
                        held[2] = text
                    return
                self._last[code] = ms
                held = self._held.pop(code, None)
                if held:
                    text = "%s (+%d more)" % (text, held[0])
            if len(self._queue) + len(self._unsaved) >= QUEUE_MAX:
                self.lost += 1
                return
            if self.lost:
                text = "%s (%d log lines lost before this)" % (text, self.lost)
                self.lost = 0
            self._queue.append("%d:%d.%03d %s %s %s" % (self.boot, ms, us % 1000, level, code,
                                                         text))
        except Exception:  # MemoryError above all: the caller's fault path must go on
            self.lost += 1

    def pending(self):
        """Lines not yet on flash."""
        return len(self._queue) + len(self._unsaved)

    def _release(self):
        """Repeats held back whose quiet window has passed are reported now, not only with
        the next event of their code (a flood that stops would never be counted)."""
        clock = self._clock
        s, us = clock.at(clock.t)
        ms = s * 1000 + us // 1000
        for code in list(self._held):
            if ms - self._last[code] >= self._quiet:
                count, level, text = self._held.pop(code)
                self._last[code] = ms
                self.event(level, code, "%s (+%d more)" % (text, count - 1))

    def flush(self, max_lines=QUEUE_MAX, flash=True):
        """Write up to max_lines queued lines to the console and the host link and, with
        flash, up to max_lines of those waiting to flash; returns how many went to flash.
        flash=False (the caller's motor is driven) keeps them in RAM for later."""
        if self._held:
            self._release()
        n = 0
        q = self._queue
        unsaved = self._unsaved
        while q and n < max_lines:
            line = q.pop(0)
            if self._console:
                try:
                    self._board.console(line)
                except Exception:
                    pass
            if self.tap is not None:
                try:
                    self.tap(line)
                except Exception:
                    pass  # a host link problem must not cost the event its flash copy
            unsaved.append(line)
            n += 1
        n = 0
        while flash and unsaved and n < max_lines:
            self._append(unsaved.pop(0))
            n += 1
        return n

    def _append(self, line):
        try:
            if self._board.append(self._path, line + "\n") >= self._max:
                _rotate(self._path, self._old)
            self.written += 1
        except OSError:
            self.flash_errors += 1


def _rotate(path, old):
    try:
        os.remove(old)
    except OSError:
        pass
    os.rename(path, old)
