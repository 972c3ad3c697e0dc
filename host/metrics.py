"""The paper's evaluation metrics on per-frame arrays (pure numpy).

Definitions (paper, Section V; ``shared/DESIGN.md`` "Metrics"):

* **Accuracy**: "the percentage of individual data points psi_t predicted by the
  classifier to be the same as ground truth" -- here a share in [0, 1].
* **Event**: "a change in intention signal" -- a frame where the ground-truth label differs
  from the previous frame's.
* **Correct event**: "a predicted event which occurs within 850 ms of the ground truth
  event, with no incorrect classifications until the next event."

All functions work in the device's binary command space: :data:`OPEN` = 1, :data:`CLOSE`
= 0. Per the paper's Table I, the instructions relax and close both train the label C, so
ground-truth intent must go through :func:`intent_to_label` first. Consequently a
relax <-> close change of intent is *not* an event here.

Settled edge cases for :func:`correct_events` (event ``k`` at frame ``i_k``, time
``T_k``, new label ``L``; next event at ``i_{k+1}``, or the end of the record):

1. A *predicted event* is a change of the command, ``cmd[j] != cmd[j-1]``, with
   ``cmd[j] == L``. The first one with ``i_k <= j < i_{k+1}`` and
   ``t_s[j] - T_k <= window_s`` (inclusive, 1e-9 s tolerance) is the event's match; its
   latency is ``t_s[j] - T_k`` (0 when the command changes on the gt frame itself).
2. The event is correct iff a match exists and ``cmd[j:i_{k+1}]`` is all ``L`` (the
   command never leaves ``L`` before the next gt change or the end of the record).
3. A command already at ``L`` at the gt change (anticipation, or a stuck command) makes
   no predicted event: not correct, latency ``None``, reason ``"already_at_label"``. If
   it leaves ``L`` and changes back to ``L`` inside the window, that change is a match
   (what happens between ``T_k`` and the match is the allowed lag).
4. A change to ``L`` later than ``window_s`` is not a match: reason ``"missed"``,
   latency ``None``.
5. The window never reaches past the next gt change; near the end of the record it is
   truncated to the frames that exist (the event is still judged, and flagged
   ``window_truncated``).
6. Command changes before the first gt change are never matches; they count as spurious.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host import datasets as ds

# Binary command / label codes (device command space).
CLOSE = 0
OPEN = 1
LABEL_NAMES = {CLOSE: "close", OPEN: "open"}

WINDOW_S = 0.85  # paper: 850 ms, allows for the median filter's lag and reaction time
_EPS = 1e-9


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
    ok = np.isin(a, (CLOSE, OPEN))
    if not np.all(ok):
        raise ValueError(
            f"{name} must hold only CLOSE=0 / OPEN=1, got {sorted(set(a[~ok].tolist()))}"
        )
    return a.astype(np.int8)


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
    """Outcome of one ground-truth event (see the module docstring for the rules).

    Attributes:
        event: the ground-truth change.
        correct: predicted within the window and held until the next gt change.
        latency_s: gt change to the matching command change; ``None`` without a match.
        match_index: frame of the matching command change, or ``None``.
        reason: ``"ok"``, ``"missed"`` (no change to the label in the window),
            ``"already_at_label"`` (command was at the label at the gt change and did not
            change to it in the window), ``"left_label"`` (matched, then left the label
            before the next gt change).
        window_truncated: the window was cut short by the end of the record.
    """

    event: Event
    correct: bool
    latency_s: float | None
    match_index: int | None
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
        """Latencies of the events that had a match (correct or not)."""
        return [r.latency_s for r in self.results if r.latency_s is not None]

    @property
    def match_indices(self) -> set[int]:
        return {r.match_index for r in self.results if r.match_index is not None}


def correct_events(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> EventReport:
    """Judge every ground-truth event (paper, Section V; rules in the module docstring).

    An event is correct if the command changes to the new label at a frame ``j`` with
    ``0 <= t_s[j] - t_gt <= window_s``, before the next gt change, and then stays at that
    label until the next gt change (or the end of the record).
    """
    c, g, t = _check(cmd, gt, t_s)
    assert t is not None
    n = c.size
    evs = events(g, t)
    cmd_changes = _changes(c)
    results: list[EventResult] = []
    for k, ev in enumerate(evs):
        end = evs[k + 1].index if k + 1 < len(evs) else n  # exclusive
        lo = np.searchsorted(cmd_changes, ev.index, side="left")
        cand = cmd_changes[lo:]
        cand = cand[
            (cand < end) & (t[cand] - ev.t_s <= window_s + _EPS) & (c[cand] == ev.label)
        ]
        truncated = k + 1 == len(evs) and float(t[-1]) - ev.t_s < window_s - _EPS
        if cand.size == 0:
            reason = "already_at_label" if c[ev.index] == ev.label else "missed"
            results.append(EventResult(ev, False, None, None, reason, truncated))
            continue
        j = int(cand[0])
        held = bool(np.all(c[j:end] == ev.label))
        results.append(
            EventResult(
                ev,
                held,
                float(t[j] - ev.t_s),
                j,
                "ok" if held else "left_label",
                truncated,
            )
        )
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
    """Frames where the command changes but which are not some event's match (the first
    change to the new label within the window after a gt change, see
    :func:`correct_events`). Includes changes before the first gt change, flicker, late
    changes and changes away from the ground truth."""
    c, g, t = _check(cmd, gt, t_s)
    matched = correct_events(c, g, t, window_s).match_indices
    ch = _changes(c)
    return np.asarray([j for j in ch if int(j) not in matched], dtype=np.int64)


def spurious_changes_per_minute(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> float:
    """Count of :func:`spurious_changes` per minute of record (:func:`duration_s`)."""
    n = spurious_changes(cmd, gt, t_s, window_s).size
    return n / (duration_s(t_s) / 60.0)


def confusion(cmd: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """2x2 frame counts: rows gt (CLOSE, OPEN), columns cmd (CLOSE, OPEN)."""
    c, g, _ = _check(cmd, gt)
    m = np.zeros((2, 2), dtype=np.int64)
    np.add.at(m, (g, c), 1)
    return m


def summary(
    cmd: np.ndarray, gt: np.ndarray, t_s: np.ndarray, window_s: float = WINDOW_S
) -> dict[str, object]:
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
