"""Training labels: the paper's Table I (instruction x device state) and the plain
open / relax / close labelling for sessions recorded without the device.

Labels are in the device's binary command space (:data:`host.metrics.OPEN` = 1,
:data:`host.metrics.CLOSE` = 0) plus :data:`UNLABELLED` = -1 for frames that are neither
trained on nor scored.

Table I (paper, Section IV-C), with the two choices the paper leaves open:

=================  ======  =======  ======
device state        open    relax    close
=================  ======  =======  ======
tendon extended      O        C        C
tendon retracting    O        --       C
tendon retracted     O        C        C
tendon extending     O        --       C     (not in the paper: the mirror of retracting)
=================  ======  =======  ======

* ``retracting + relax`` is empty in the paper. Those frames are **unlabelled**: excluded
  from training and from scoring. The protocol never asks for them (the subject keeps
  opening while the tendon retracts); they occur only when the instruction and the motion
  disagree, e.g. the experimenter says "relax" before the tendon has finished retracting,
  and the EMG is then a mix of the transition and the device moving the hand.
* ``extending`` is the mirror of ``retracting``: the protocol has the subject keep
  closing while the tendon extends (C); the instruction that agrees with the motion (close)
  keeps its label, the one that opposes it (open) keeps its label too (O: an attempt to
  open is what the device must detect, whatever the tendon does), and relax during the
  motion is the same off-protocol transition as relax while retracting, so unlabelled.

Without the device (plain labelling, the paper's "EMG control without the device
operating" and the public datasets): open -> O, relax -> C, close -> C.
"""

from __future__ import annotations

import numpy as np

from host import datasets as ds
from host import metrics

UNLABELLED = -1

# Device states (the session format's `device` column; NO_DEVICE when blank).
NO_DEVICE = -1
EXTENDED = 0
RETRACTING = 1
RETRACTED = 2
EXTENDING = 3
DEVICE_NAMES = {
    EXTENDED: "extended",
    RETRACTING: "retracting",
    RETRACTED: "retracted",
    EXTENDING: "extending",
}
DEVICE_CODES = {name: code for code, name in DEVICE_NAMES.items()}
INSTRUCTION_NAMES = dict(ds.INTENT_NAMES)  # relax / open / close
INSTRUCTION_CODES = {name: code for code, name in INSTRUCTION_NAMES.items()}

_O, _C, _U = metrics.OPEN, metrics.CLOSE, UNLABELLED

# (device state, instruction) -> label. Every combination is listed, none is implied.
TABLE_I: dict[tuple[int, int], int] = {
    (EXTENDED, ds.OPEN): _O,
    (EXTENDED, ds.RELAX): _C,
    (EXTENDED, ds.CLOSE): _C,
    (RETRACTING, ds.OPEN): _O,
    (RETRACTING, ds.RELAX): _U,
    (RETRACTING, ds.CLOSE): _C,
    (RETRACTED, ds.OPEN): _O,
    (RETRACTED, ds.RELAX): _C,
    (RETRACTED, ds.CLOSE): _C,
    (EXTENDING, ds.OPEN): _O,
    (EXTENDING, ds.RELAX): _U,
    (EXTENDING, ds.CLOSE): _C,
}

PLAIN: dict[int, int] = {ds.OPEN: _O, ds.RELAX: _C, ds.CLOSE: _C}

TABLE1 = "table1"
PLAIN_SCHEME = "plain"
SCHEMES = (TABLE1, PLAIN_SCHEME)


def table1(instruction: np.ndarray, device: np.ndarray) -> np.ndarray:
    """Table I labels for per-frame instruction and device-state codes.

    Raises ``ValueError`` for an unknown instruction or device-state code (including
    :data:`NO_DEVICE`: a frame without device state has no Table I row).
    """
    ins = np.asarray(instruction)
    dev = np.asarray(device)
    if ins.shape != dev.shape:
        raise ValueError(f"instruction {ins.shape} and device {dev.shape} differ in shape")
    out = np.full(ins.shape, UNLABELLED, dtype=np.int8)
    seen = np.zeros(ins.shape, dtype=bool)
    for (d, i), lab in TABLE_I.items():
        m = (dev == d) & (ins == i)
        out[m] = lab
        seen |= m
    if not np.all(seen):
        k = int(np.flatnonzero(~seen)[0])
        raise ValueError(
            f"no Table I entry for device state {int(dev[k])} and instruction {int(ins[k])} "
            f"(frame {k})"
        )
    return out


def plain(instruction: np.ndarray) -> np.ndarray:
    """open -> OPEN; relax, close -> CLOSE (sessions without the device)."""
    ins = np.asarray(instruction)
    out = np.full(ins.shape, UNLABELLED, dtype=np.int8)
    seen = np.zeros(ins.shape, dtype=bool)
    for i, lab in PLAIN.items():
        m = ins == i
        out[m] = lab
        seen |= m
    if not np.all(seen):
        k = int(np.flatnonzero(~seen)[0])
        raise ValueError(f"unknown instruction code {int(ins[k])} (frame {k})")
    return out


def scheme_for(device: np.ndarray | None) -> str:
    """Table I when the session carries device state, plain labelling otherwise."""
    if device is None:
        return PLAIN_SCHEME
    dev = np.asarray(device)
    return PLAIN_SCHEME if dev.size == 0 or np.all(dev == NO_DEVICE) else TABLE1


def label(
    instruction: np.ndarray, device: np.ndarray | None, scheme: str = "auto"
) -> tuple[np.ndarray, str]:
    """Labels and the scheme used. ``scheme`` is ``"auto"`` (:func:`scheme_for`),
    ``"table1"`` (needs device state on every frame) or ``"plain"`` (ignores it)."""
    if scheme == "auto":
        scheme = scheme_for(device)
    if scheme == TABLE1:
        if device is None or np.any(np.asarray(device) == NO_DEVICE):
            raise ValueError("Table I labelling needs the device state on every frame")
        return table1(instruction, device), TABLE1
    if scheme == PLAIN_SCHEME:
        return plain(instruction), PLAIN_SCHEME
    raise ValueError(f"unknown labelling scheme {scheme!r} (auto, {', '.join(SCHEMES)})")
