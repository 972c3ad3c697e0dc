"""Event log: one line per event to the console and appended to flash.

Lines are `t_ms LEVEL CODE text`. Repeats of one code within `quiet_ms` are counted, not
written, so a stream of corrupt packets cannot flood the flash; the count is reported
with the next line of that code.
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

    def event(self, level, code, text, now=None):
        if now is None:
            now = self._board.ticks_us()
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
