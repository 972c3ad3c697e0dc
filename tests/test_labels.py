"""Table I labelling (instruction x device state) and the plain labelling, walked whole."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from host import datasets as ds
from host import evaluate as ev
from host import labels as lb
from host import metrics
from host.session import Session, from_recording

OP, C, U = metrics.OPEN, metrics.CLOSE, lb.UNLABELLED

# The paper's Table I, row by row (columns open, relax, close), plus the documented
# mirror row for "extending". Written out here, not derived from the module under test.
EXPECTED = {
    "extended": {"open": OP, "relax": C, "close": C},
    "retracting": {"open": OP, "relax": U, "close": C},
    "retracted": {"open": OP, "relax": C, "close": C},
    "extending": {"open": OP, "relax": U, "close": C},
}


def test_table_i_walks_every_cell() -> None:
    cells = list(itertools.product(EXPECTED, ("open", "relax", "close")))
    assert len(cells) == 12
    ins = np.array([lb.INSTRUCTION_CODES[i] for _, i in cells])
    dev = np.array([lb.DEVICE_CODES[d] for d, _ in cells])
    got = lb.table1(ins, dev)
    want = np.array([EXPECTED[d][i] for d, i in cells])
    assert got.tolist() == want.tolist()
    for (d, i), g in zip(cells, got.tolist(), strict=True):  # and one cell at a time
        assert lb.table1(np.array([lb.INSTRUCTION_CODES[i]]),
                         np.array([lb.DEVICE_CODES[d]])).tolist() == [EXPECTED[d][i]], (d, i)
        assert g == EXPECTED[d][i]
    assert set(lb.TABLE_I) == {(lb.DEVICE_CODES[d], lb.INSTRUCTION_CODES[i]) for d, i in cells}


def test_open_is_open_in_every_device_state_and_close_is_close() -> None:
    for d in lb.DEVICE_NAMES:
        assert lb.TABLE_I[(d, ds.OPEN)] == OP
        assert lb.TABLE_I[(d, ds.CLOSE)] == C


def test_plain_labelling() -> None:
    ins = np.array([ds.RELAX, ds.OPEN, ds.CLOSE, ds.OPEN])
    assert lb.plain(ins).tolist() == [C, OP, C, OP]


def test_unknown_codes_are_refused() -> None:
    with pytest.raises(ValueError, match="no Table I entry"):
        lb.table1(np.array([ds.OPEN]), np.array([7]))
    with pytest.raises(ValueError, match="no Table I entry"):
        lb.table1(np.array([ds.OPEN]), np.array([lb.NO_DEVICE]))
    with pytest.raises(ValueError, match="unknown instruction"):
        lb.plain(np.array([5]))
    with pytest.raises(ValueError, match="unknown labelling scheme"):
        lb.label(np.array([ds.OPEN]), None, "fancy")


def test_scheme_follows_the_device_column() -> None:
    ins = np.array([ds.RELAX, ds.OPEN])
    assert lb.label(ins, None)[1] == "plain"
    assert lb.label(ins, np.array([lb.NO_DEVICE] * 2))[1] == "plain"
    labs, scheme = lb.label(ins, np.array([lb.RETRACTING, lb.RETRACTING]))
    assert scheme == "table1" and labs.tolist() == [U, OP]
    # plain may be forced on a device session; Table I may not be forced without one
    assert lb.label(ins, np.array([lb.RETRACTING] * 2), "plain")[0].tolist() == [C, OP]
    with pytest.raises(ValueError, match="device state on every frame"):
        lb.label(ins, None, "table1")


def _session(instr: list[int], dev: list[int], rate: float = 50.0) -> Session:
    n = len(instr)
    rng = np.random.default_rng(0)
    rec = ds.Recording(
        emg=rng.integers(0, 1000, size=(n, 8)).astype(np.int32),
        labels=np.array(instr, dtype=np.int32), intent=np.array(instr, dtype=np.int8),
        t_s=np.arange(n) / rate, rate_hz=rate, emg_mode=ds.EMG_MODE_ENVELOPE, source="mem")
    s = from_recording(rec, {"subject": "t"})
    return Session(rec=rec, device=np.array(dev, dtype=np.int8),
                   position_mm=np.zeros(n), force_n=np.zeros(n), meta=s.meta)


def test_frames_carry_table_i_labels_and_unlabelled_frames_are_not_scored() -> None:
    # relax/extended, open/extended, open/retracting, relax/retracting (unlabelled),
    # relax/retracted, close/extending
    plan = [(ds.RELAX, lb.EXTENDED, 60), (ds.OPEN, lb.EXTENDED, 40), (ds.OPEN, lb.RETRACTING, 30),
            (ds.RELAX, lb.RETRACTING, 20), (ds.RELAX, lb.RETRACTED, 40),
            (ds.CLOSE, lb.EXTENDING, 30)]
    instr = [i for i, _, n in plan for _ in range(n)]
    dev = [d for _, d, n in plan for _ in range(n)]
    fr = ev.session_frames(_session(instr, dev))
    assert fr.scheme == "table1"
    want = [OP if i == ds.OPEN else (U if (i == ds.RELAX and d == lb.RETRACTING) else C)
            for i, d in zip(instr, dev, strict=True)]
    assert fr.labels.tolist() == want
    assert int(np.sum(fr.labels == U)) == 20
    # a command that is wrong on every unlabelled frame costs nothing
    cmd = np.where(fr.labels == OP, OP, C).astype(np.int8)
    cmd[fr.labels == U] = OP
    s = ev.score(cmd, fr.labels, fr.t_s)
    assert s["accuracy"] == 1.0 and s["n_unlabelled_frames"] == 20
    assert s["n_frames"] == len(instr) - 20
    # ... but is counted where the frames are labelled
    cmd2 = cmd.copy()
    cmd2[fr.labels == C] = OP
    assert ev.score(cmd2, fr.labels, fr.t_s)["accuracy"] < 0.5
