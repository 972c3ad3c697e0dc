"""The paper's evaluation metrics on per-frame arrays (pure numpy): the one implementation
every score in the project goes through (training's cross-validation, ``orthosis
evaluate``, ``host.evidence``, the HIL demo and the study). Documented with worked
examples in ``docs/metrics.md``.

Definitions (paper, Section V; ``shared/DESIGN.md`` "Metrics"):

* **Accuracy**: share of frames whose command equals the ground-truth label.
* **Event**: a change of the ground-truth label: a frame whose label differs from the
  previous frame's.
* **Correct event**: the command equals the new label at some frame within 850 ms of the
  ground-truth change and stays equal until the next ground-truth change (or the end of
  the record). A command already equal at the change is correct at 0 ms.
* **Latency**: time from the ground-truth change to that frame, over correct events only.
* **Spurious changes**: command changes that are not the first switch to the new label
  within 850 ms of a ground-truth change, per minute of recording.

All functions work in the device's binary command space: :data:`OPEN` = 1, :data:`CLOSE`
= 0. Per the paper's Table I, the instructions relax and close both train the label C, so
ground-truth intent must go through :func:`intent_to_label` first; a relax <-> close
change of intent is *not* an event.

Rules, for event ``k`` at frame ``i_k`` (time ``T_k``) with new label ``L``; its span runs
to the next event's frame ``i_{k+1}`` (exclusive), or to the end of the record:

1. The event's *settling frame* ``j*`` is the first frame of its span from which the
   command stays ``L`` to the end of the span (``i_k`` itself if it is at ``L`` all
   along). The event is correct iff ``j*`` exists and ``t_s[j*] - T_k <= window_s``
   (inclusive, 1e-9 s tolerance); its latency is then ``t_s[j*] - T_k``. So a command
   that is at ``L`` when the label changes and stays there is correct at 0 ms; one that
   is at ``L``, leaves, and comes back inside the window is correct at the time it came
   back (what happens before is the allowed lag).
2. A failed event's reason: ``"left_label"`` (the command was at ``L`` inside the window
   but did not stay), ``"late"`` (it reached ``L`` only after the window, then stayed),
   ``"missed"`` (not at ``L`` in the window, and not at the end of the span either).
3. The event's *switch* is the first command change to ``L`` inside its span within
   ``window_s`` of ``T_k``, if there is one: the one command change the event accounts
   for. Every other command change is spurious: changes before the first event, flicker,
   late changes, changes away from the ground truth.
4. The window never reaches past the next event; near the end of the record it is cut to
   the frames that exist (the event is still judged, and flagged ``window_truncated``).
5. A record's duration is ``t_s[-1] - t_s[0]`` plus one median frame period.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from host import datasets as ds

# Binary command / label codes (device command space).
CLOSE = 0
OPEN = 1
LABEL_NAMES = {CLOSE: "close", OPEN: "open"}

WINDOW_S = 0.85  # paper: 850 ms, allows for the median filter's lag and reaction time
_EPS = 1e-9
REASONS = ("ok", "left_label", "late", "missed")


def intent_to_label(intent: np.ndarray) -> np.ndarray:
    """Map intent codes to binary labels (Table I): open -> OPEN; relax, close -> CLOSE.

    Raises ``ValueError`` for codes other than ``ds.RELAX``, ``ds.OPEN``, ``ds.CLOSE``.
    """
    a = np.asarray(intent)
    known = np.isin(a, (ds.RELAX, ds.OPEN, ds.CLOSE))
    if not np.all(known):
        raise ValueError(f"unknown intent code(s) {sorted(set(a[~known].tolist()))}")
    return np.where(a == ds.OPEN, OPEN, CLOSE).astype(np.int8)


def _binary(name: str, x: np.ndarray) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    ok = (a == CLOSE) | (a == OPEN)
    if not ok.all():
        raise ValueError(
            f"{name} must hold only CLOSE=0 / OPEN=1, got {sorted(set(a[~ok].tolist()))}"
        )
    return a.astype(np.int8, copy=False)


def _check(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    c = _binary("cmd", cmd)
    g = _binary("gt", gt)
    if c.shape != g.shape:
        raise ValueError(f"cmd and gt differ in length: {c.shape[0]} vs {g.shape[0]}")
    if c.size == 0:
        raise ValueError("empty record")
    t = None
    if t_s is not None:
        t = np.asarray(t_s, dtype=np.float64)
        if t.shape != g.shape:
            raise ValueError(f"t_s length {t.shape} differs from gt {g.shape}")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("t_s must be strictly increasing")
    return c, g, t


def _changes(x: np.ndarray) -> np.ndarray:
    """Indices ``j >= 1`` with ``x[j] != x[j-1]``."""
    return np.flatnonzero(x[1:] != x[:-1]) + 1


def accuracy(cmd: np.ndarray, gt: np.ndarray) -> float:
    """Share of frames with ``cmd == gt`` (paper's prediction accuracy, as a fraction)."""
    c, g, _ = _check(cmd, gt)
    return float(np.mean(c == g))


@dataclass(frozen=True)
class Event:
    """A ground-truth change: at frame ``index`` (time ``t_s``) gt becomes ``label``."""

    index: int
    t_s: float
    label: int
    prev_label: int


def events(gt: np.ndarray, t_s: np.ndarray) -> list[Event]:
    """Ground-truth events: every frame whose label differs from the previous frame's."""
    g = _binary("gt", gt)
    t = np.asarray(t_s, dtype=np.float64)
    if t.shape != g.shape:
        raise ValueError(f"t_s length {t.shape} differs from gt {g.shape}")
    return [Event(int(i), float(t[i]), int(g[i]), int(g[i - 1])) for i in _changes(g)]


@dataclass(frozen=True)
class EventResult:
    """Outcome of one ground-truth event (rules in the module docstring).

    Attributes:
        event: the ground-truth change.
        correct: at the label within the window and held until the next gt change.
        latency_s: gt change to the settling frame, for correct events; else ``None``.
        settle_index: the settling frame (rule 1) of a correct event, else ``None``.
        switch_index: the event's switch (rule 3): the first command change to the label
            inside the window, or ``None`` (none, or the command was there already).
        reason: ``"ok"``, ``"left_label"``, ``"late"`` or ``"missed"`` (rule 2).
        window_truncated: the window was cut short by the end of the record.
    """

    event: Event
    correct: bool
    latency_s: float | None
    settle_index: int | None
    switch_index: int | None
    reason: str
    window_truncated: bool


@dataclass(frozen=True)
class EventReport:
    """Per-event results and totals of :func:`correct_events`."""

    results: list[EventResult]
    window_s: float

    @property
    def n_events(self) -> int:
        return len(self.results)

    @property
    def n_correct(self) -> int:
        return sum(r.correct for r in self.results)

    @property
    def latencies_s(self) -> list[float]:
        """Latencies of the correct events (the only ones that have one)."""
        return [r.latency_s for r in self.results if r.latency_s is not None]

    @property
    def switch_indices(self) -> set[int]:
        return {r.switch_index for r in self.results if r.switch_index is not None}


def correct_events(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> EventReport:
    """Judge every ground-truth event (paper, Section V; rules in the module docstring)."""
    c, g, t = _check(cmd, gt, t_s)
    assert t is not None
    n = c.size
    evs = events(g, t)
    cmd_changes = _changes(c)
    results: list[EventResult] = []
    for k, ev in enumerate(evs):
        end = evs[k + 1].index if k + 1 < len(evs) else n  # exclusive
        span = c[ev.index:end]
        in_window = t[ev.index:end] - ev.t_s <= window_s + _EPS
        off = np.flatnonzero(span != ev.label)
        settle = None
        if span[-1] == ev.label:
            settle = ev.index + (int(off[-1]) + 1 if off.size else 0)
        correct = settle is not None and bool(t[settle] - ev.t_s <= window_s + _EPS)
        lo = np.searchsorted(cmd_changes, ev.index, side="left")
        cand = cmd_changes[lo:]
        cand = cand[(cand < end) & (t[cand] - ev.t_s <= window_s + _EPS)
                    & (c[cand] == ev.label)]
        switch = int(cand[0]) if cand.size else None
        if correct:
            reason = "ok"
        elif np.any(span[in_window] == ev.label):
            reason = "left_label"
        elif settle is not None:
            reason = "late"
        else:
            reason = "missed"
        truncated = k + 1 == len(evs) and float(t[-1]) - ev.t_s < window_s - _EPS
        results.append(EventResult(
            ev, correct, float(t[settle] - ev.t_s) if correct and settle is not None else None,
            settle if correct else None, switch, reason, truncated))
    return EventReport(results, float(window_s))


def duration_s(t_s: np.ndarray) -> float:
    """Record length: ``t_s[-1] - t_s[0]`` plus one median frame period (n frames span n
    periods). Needs at least two frames."""
    t = np.asarray(t_s, dtype=np.float64)
    if t.size < 2:
        raise ValueError("duration needs at least two frames")
    return float(t[-1] - t[0] + np.median(np.diff(t)))


def spurious_changes(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> np.ndarray:
    """Frames where the command changes but which are no event's switch (rule 3)."""
    c, g, t = _check(cmd, gt, t_s)
    return _spurious(c, correct_events(c, g, t, window_s))


def _spurious(c: np.ndarray, rep: EventReport) -> np.ndarray:
    switched = rep.switch_indices
    ch = _changes(c)
    return np.asarray([j for j in ch.tolist() if j not in switched], dtype=np.int64)


def judge(cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
          ) -> tuple[EventReport, np.ndarray, np.ndarray]:
    """(:func:`correct_events`, :func:`spurious_changes`, :func:`sustained_spurious`) in
    one pass: what a threshold grid asks of every pair."""
    c, g, t = _check(cmd, gt, t_s)
    rep = correct_events(c, g, t, window_s)
    return rep, _spurious(c, rep), sustained_spurious(c, g, t, window_s)


def spurious_changes_per_minute(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> float:
    """Count of :func:`spurious_changes` per minute of record (:func:`duration_s`)."""
    n = spurious_changes(cmd, gt, t_s, window_s).size
    return n / (duration_s(t_s) / 60.0)


def sustained_spurious(cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray,
                       window_s: float = WINDOW_S) -> np.ndarray:
    """Command changes *away from* the ground truth while the intent is sustained: at
    least ``window_s`` after the latest ground-truth change (or after the start of the
    record when there is none). What the paper's thresholds must avoid ("no spurious
    errors during sustained hand commands"); a subset of :func:`spurious_changes`."""
    c, g, t = _check(cmd, gt, t_s)
    assert t is not None
    ch = _changes(c)
    ch = ch[c[ch] != g[ch]]
    if ch.size == 0:
        return ch.astype(np.int64)
    gch = _changes(g)
    if gch.size == 0:
        since = t[ch] - t[0]
    else:
        k = np.searchsorted(gch, ch, side="right") - 1
        since = np.where(k >= 0, t[ch] - t[gch[np.maximum(k, 0)]], t[ch] - t[0])
    return ch[since >= window_s - _EPS].astype(np.int64)


def confusion(cmd: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """2x2 frame counts: rows gt (CLOSE, OPEN), columns cmd (CLOSE, OPEN)."""
    c, g, _ = _check(cmd, gt)
    m = np.zeros((2, 2), dtype=np.int64)
    np.add.at(m, (g, c), 1)
    return m


def summary(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> dict[str, Any]:
    """All metrics in one plain dict (JSON-friendly) for printing or logging."""
    c, g, t = _check(cmd, gt, t_s)
    assert t is not None
    rep = correct_events(c, g, t, window_s)
    spur = spurious_changes(c, g, t, window_s)
    dur = duration_s(t) if t.size > 1 else 0.0
    lat = rep.latencies_s
    return {
        "n_frames": int(c.size),
        "duration_s": dur,
        "accuracy": accuracy(c, g),
        "window_s": float(window_s),
        "n_events": rep.n_events,
        "n_correct": rep.n_correct,
        "correct_share": (rep.n_correct / rep.n_events) if rep.n_events else None,
        "latencies_s": lat,
        "median_latency_s": float(np.median(lat)) if lat else None,
        "event_reasons": [r.reason for r in rep.results],
        "n_spurious_changes": int(spur.size),
        "spurious_changes_per_min": (spur.size / (dur / 60.0)) if dur > 0 else None,
        "confusion": confusion(c, g).tolist(),
    }


def pooled(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Totals over several scored records (each a :func:`summary`): frames and events
    add up, accuracy is frame-weighted, the median latency is over every correct event of
    every record, spurious changes per minute over the total duration."""
    if not parts:
        raise ValueError("nothing to pool")
    n = sum(int(p["n_frames"]) for p in parts)
    dur = sum(float(p["duration_s"]) for p in parts)
    ev = sum(int(p["n_events"]) for p in parts)
    ok = sum(int(p["n_correct"]) for p in parts)
    lat = [float(x) for p in parts for x in p["latencies_s"]]
    spur = sum(int(p["n_spurious_changes"]) for p in parts)
    return {
        "records": len(parts),
        "n_frames": n,
        "duration_s": dur,
        "accuracy": sum(float(p["accuracy"]) * int(p["n_frames"]) for p in parts) / n,
        "n_events": ev,
        "n_correct": ok,
        "correct_share": ok / ev if ev else None,
        "latencies_s": lat,
        "median_latency_s": float(np.median(lat)) if lat else None,
        "n_spurious_changes": spur,
        "spurious_changes_per_min": spur / (dur / 60.0) if dur > 0 else None,
        "confusion": np.sum([np.asarray(p["confusion"]) for p in parts], axis=0).tolist(),
    }
