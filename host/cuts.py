"""Cutting a session into rounds or halves for leave-one-round-out and within-session
evaluation: ``orthosis train|evaluate --cut SPEC`` keeps a part, ``--drop SPEC`` removes
it (train on all rounds but one with ``--drop``, evaluate on that one with ``--cut``).

SPEC is one of

* ``A:B`` -- session time from A to B seconds (half-open, from the session's first
  sample; either side may be empty: ``:30``, ``30:``);
* ``A%:B%`` -- the same as shares of the session's duration (``:50%`` the first half,
  ``50%:`` the second);
* ``cycles:I-J`` (or ``cycles:I``) -- open/close cycles I to J, 1-based and inclusive, as
  the training's cross-validation counts them (``host.thresholds.cycles``: every gesture
  instruction with half of the relax on either side).

A dropped middle part joins the rest end to end (time made continuous), as if the
session had been recorded without it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np

from host import datasets as ds
from host import labels as lb
from host import thresholds as th
from host.evaluate import Refused
from host.session import Session

_TIME = re.compile(r"^\s*([0-9.]*)(%?)\s*:\s*([0-9.]*)(%?)\s*$")
_CYCLES = re.compile(r"^\s*cycles\s*:\s*(\d+)\s*(?:-\s*(\d+))?\s*$")


@dataclass(frozen=True)
class Cut:
    """A part of a session: seconds (``unit="s"``), shares (``"%"``) or cycles."""

    unit: str
    start: float | None
    stop: float | None
    text: str

    def __str__(self) -> str:
        return self.text


def parse(text: str) -> Cut:
    """A cut from its command-line form (module docstring); ValueError says what is wrong."""
    m = _CYCLES.match(text)
    if m:
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if a < 1 or b < a:
            raise ValueError(f"cut {text!r}: cycles are 1-based, first <= last")
        return Cut("cycles", float(a), float(b), text)
    m = _TIME.match(text)
    if not m:
        raise ValueError(f"cut {text!r}: expected A:B (seconds), A%:B% or cycles:I-J")
    a, pa, b, pb = m.groups()
    if a and b and bool(pa) != bool(pb):
        raise ValueError(f"cut {text!r}: both ends in seconds or both in %")
    unit = "%" if (pa or pb) else "s"
    try:
        start = float(a) if a else None
        stop = float(b) if b else None
    except ValueError:
        raise ValueError(f"cut {text!r}: not a number") from None
    if start is not None and stop is not None and stop <= start:
        raise ValueError(f"cut {text!r}: the end must come after the start")
    if unit == "%" and any(v is not None and not 0 <= v <= 100 for v in (start, stop)):
        raise ValueError(f"cut {text!r}: shares must be 0..100 %")
    return Cut(unit, start, stop, text)


def sample_range(session: Session, cut: Cut) -> tuple[int, int]:
    """Half-open sample range of the cut (Refused if it holds nothing)."""
    n = len(session)
    t = session.rec.t_s - session.rec.t_s[0]
    if cut.unit == "cycles":
        labels, _ = lb.label(session.instruction, session.device if session.has_device
                             else None, "auto")
        cyc = th.cycles(labels, session.instruction)
        a, b = int(cut.start or 1), int(cut.stop or 1)
        if b > len(cyc):
            raise Refused(f"{session.name}: cut {cut}: the session has {len(cyc)} cycles")
        lo, hi = cyc[a - 1].start, cyc[b - 1].stop
    else:
        span = float(t[-1]) + 1.0 / session.rec.rate_hz if n else 0.0
        scale = span / 100.0 if cut.unit == "%" else 1.0
        t0 = -np.inf if cut.start is None else cut.start * scale
        t1 = np.inf if cut.stop is None else cut.stop * scale
        idx = np.flatnonzero((t >= t0 - 1e-9) & (t < t1 - 1e-9))
        if idx.size == 0:
            raise Refused(f"{session.name}: cut {cut} holds no samples "
                          f"(the session spans {span:.2f} s)")
        lo, hi = int(idx[0]), int(idx[-1]) + 1
    if hi <= lo:
        raise Refused(f"{session.name}: cut {cut} holds no samples")
    return lo, hi


def take(session: Session, idx: np.ndarray) -> Session:
    rec = session.rec
    r = replace(rec, emg=rec.emg[idx], labels=rec.labels[idx], intent=rec.intent[idx],
                t_s=rec.t_s[idx])
    return replace(session, rec=r, device=session.device[idx],
                   position_mm=session.position_mm[idx], force_n=session.force_n[idx])


def keep(session: Session, cut: Cut) -> Session:
    """The part of the session the cut names (times kept, not rebased)."""
    a, b = sample_range(session, cut)
    s = take(session, np.arange(a, b))
    return replace(s, meta={**s.meta, "name": f"{session.name}[{cut}]"})


def drop(session: Session, cut: Cut) -> Session:
    """The session without the part the cut names, the rest joined end to end."""
    a, b = sample_range(session, cut)
    if a == 0 and b == len(session):
        raise Refused(f"{session.name}: dropping {cut} leaves nothing")
    before, after = take(session, np.arange(0, a)), take(session, np.arange(b, len(session)))
    parts = [p for p in (before, after) if len(p)]
    if len(parts) == 1:
        s = parts[0]
    else:
        rec = ds.concat([p.rec for p in parts])
        s = replace(before, rec=replace(rec, source=session.rec.source),
                    device=np.concatenate([p.device for p in parts]),
                    position_mm=np.concatenate([p.position_mm for p in parts]),
                    force_n=np.concatenate([p.force_n for p in parts]))
    return replace(s, meta={**s.meta, "name": f"{session.name}[-{cut}]"})
