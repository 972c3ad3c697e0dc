"""Event log: one line per event to the console and appended to flash.

Lines are `t_ms LEVEL CODE text`. Events that can come in floods (corrupt packets) are
logged with quiet=True: their repeats within `quiet_ms` are counted, not written, and the
count goes with the next line of that code. Faults and state changes are never held back.
"""
from core.config import _join
from core.ticks import diff

LOG_FILE = "events.log"


class EventLog:
    def __init__(self, board, max_bytes, quiet_ms=1000):
        self._board = board
        self._path = _join(board.ROOT, LOG_FILE)
        self._max = max_bytes
        self._quiet = quiet_ms * 1000
        self._last = {}
        self._held = {}
        self.lines = 0
        self.tap = None  # also hand each line to this (the host link), if set

    def event(self, level, code, text, now=None, quiet=False):
        if now is None:
            now = self._board.ticks_us()
        if quiet:
            last = self._last.get(code)
            if last is not None and diff(now, last) < self._quiet:
                self._held[code] = self._held.get(code, 0) + 1
                return
            self._last[code] = now
            held = self._held.pop(code, 0)
            if held:
                text = "%s (+%d more)" % (text, held)
        line = "%d %s %s %s" % (now // 1000, level, code, text)
        self._board.console(line)
        if self.tap is not None:
            try:
                self.tap(line)
            except Exception:
                pass  # a host link problem must not cost the event its flash copy
        self._append(line)
        self.lines += 1

    def _append(self, line):
        try:
            with open(self._path, "a") as f:
                if f.seek(0, 2) > self._max:  # full: keep the console copy only
                    return
                f.write(line)
                f.write("\n")
        except OSError:
            pass
