"""The device's event-log lines (firmware/core/log.py): `boot:t_ms LEVEL CODE text`, t_ms
with three decimals (microseconds)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Record:
    boot: int  # the device's boot count
    t_ms: float  # uptime in that boot, never wrapping, to the microsecond
    level: str  # I, W, E
    code: str
    text: str

    @property
    def word(self) -> str:
        """The first word of the text (FAULT/CLEAR lines: the fault's name)."""
        return self.text.split(" ", 1)[0] if self.text else ""


def parse(line: str) -> Record | None:
    """One log line, or None for anything else (console noise, a torn line)."""
    parts = line.split(" ", 3)
    if len(parts) < 3:
        return None
    stamp, level, code = parts[0], parts[1], parts[2]
    boot, sep, ms = stamp.partition(":")
    whole, dot, frac = ms.partition(".")
    if not sep or not boot.isdigit() or not whole.isdigit() or (dot and not frac.isdigit()):
        return None
    return Record(int(boot), float(ms), level, code, parts[3] if len(parts) > 3 else "")


def records(lines: list[str]) -> list[Record]:
    return [r for r in map(parse, lines) if r is not None]
