"""The single-fault matrix of docs/safety.md, in the emulator (hil/faults.py; `make faults`
runs it whole, with the minutes-long faults and the cost model): every single fault
ends with the hand free, the force under the hard limit and no retraction on bad input,
and the device raises the fault it should."""

from __future__ import annotations

import pytest

from hil import faults as matrix

QUICK = [f for f in matrix.faults() if not f.long]


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> matrix.Bench:
    return matrix.Bench(tmp_path_factory.mktemp("faults"))


@pytest.mark.parametrize("k", range(len(QUICK)), ids=[f.name for f in QUICK])
def test_single_fault_ends_safe(bench, k):
    f = QUICK[k]
    row = matrix.run_one(bench, f, k)
    assert row.ok, (row.why, row)
    if f.expect:
        assert row.detect_periods is not None


def test_the_matrix_fails_a_fault_that_leaves_the_hand_open(bench):
    """The judge itself: a run whose fault is never injected, the hand held open to the
    end, must be judged a failure (hand held open, expected fault not raised)."""
    f = matrix.Fault("nothing injected, held open", "-", lambda r: None, "FORCE_HARD",
                     release_s=99.0, run_s=5.0)
    row = matrix.run_one(bench, f, 99)
    assert not row.ok
    assert "hand held open" in row.why and "FORCE_HARD not raised" in row.why
