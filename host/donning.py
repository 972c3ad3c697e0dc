"""Donning calibration on the host: the statistics ``core.donning`` gathers on the device,
from recorded sessions, and the map a calibration recording gives against a model's
reference. Everything goes through the firmware's own ``core.donning`` (one
implementation), so a map computed here is the one the device computes.

* :func:`means` -- the training donning's reference: mean |x| per channel over every
  relax, open and close stretch of the training sessions, each stretch's first
  ``skip_s`` left out (the reaction to the cue), as the device's procedure does.
* :func:`calibrate` -- a new donning's map from a short calibration recording (rest, one
  open, one close; labelled by its cues) against a reference.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from host import datasets as ds
from host.evaluate import Refused
from host.firmware import use_firmware
from host.session import Session

use_firmware()
from core import donning, donning_run  # noqa: E402

SKIP_S = donning.SKIP_MS / 1000.0
PHASE_OF = {ds.RELAX: donning.REST, ds.OPEN: donning.OPEN, ds.CLOSE: donning.CLOSE}
GAIN_MODES = donning.GAIN_MODES


def stats(sessions: Sequence[Session], skip_s: float = SKIP_S) -> Any:
    """``core.donning_run.Stats`` over the sessions' stretches of each instruction."""
    if skip_s < 0:
        raise ValueError(f"skip_s must be >= 0, got {skip_s}")
    st = donning_run.Stats()
    for s in sessions:
        ins = np.asarray(s.instruction)
        t = s.rec.t_s
        if ins.size == 0:
            continue
        edges = np.flatnonzero(np.diff(ins)) + 1
        starts = np.concatenate([[0], edges])
        run_start = t[starts[np.searchsorted(starts, np.arange(ins.size), side="right") - 1]]
        use = np.flatnonzero(t - run_start >= skip_s - 1e-9)
        rows = s.rec.emg.tolist()
        for i in use.tolist():
            st.add(rows[i], PHASE_OF[int(ins[i])])
    return st


def means(sessions: Sequence[Session], skip_s: float = SKIP_S) -> list:
    """[rest, open, close] mean |x| per channel (1/16), the reference a package carries."""
    m = stats(sessions, skip_s).means()
    if m[donning.REST] is None or m[donning.OPEN] is None:
        raise Refused("the donning reference needs relax and open stretches in the training "
                      "data")
    return m


def calibrate(reference: list, calibration: Session, gain_mode: str = "channel",
              rotate: bool = True, skip_s: float = SKIP_S) -> Any:
    """The ``core.donning.ChannelMap`` a calibration recording gives against a reference."""
    if gain_mode not in GAIN_MODES:
        raise ValueError(f"gain_mode must be one of {GAIN_MODES}, got {gain_mode!r}")
    m = stats([calibration], skip_s).means()
    try:
        return donning_run.estimate(reference, m, gain_mode, rotate)
    except ValueError as e:
        raise Refused(f"donning calibration {calibration.name}: {e}") from None


def identity() -> Any:
    return donning.ChannelMap()


def rotated(session: Session, shift: int) -> Session:
    """The session as a band rotated by ``shift`` electrodes would have recorded it:
    what electrode c saw, electrode c + shift sees (``np.roll``)."""
    from dataclasses import replace

    emg = np.roll(session.rec.emg, int(shift), axis=1)
    return replace(session, rec=replace(session.rec, emg=emg))
