"""The peers host.evidence measures against (LDA + majority vote, the paper's pipeline) and
the evidence's own splits: known answers and small real runs."""

from __future__ import annotations

import numpy as np
import pytest

from host import evaluate as ev
from host import evidence, peers
from host import thresholds as th


def test_majority_vote_known_answers() -> None:
    pred = np.array([1, 1, 0, 1, 1, 0, 0, 0, 1, 0])
    # votes 3: CLOSE until three decisions exist, then the majority of the last three
    assert peers.majority(pred, 3).tolist() == [0, 0, 1, 1, 1, 1, 0, 0, 0, 0]
    assert peers.majority(pred, 1).tolist() == pred.tolist()
    assert peers.majority(pred[:2], 5).tolist() == [0, 0]
    with pytest.raises(ValueError, match="odd"):
        peers.majority(pred, 4)


def test_lda_peer_tunes_on_training_cycles_and_commands_a_stream() -> None:
    train, test = evidence.within_split(evidence.DATA / "78945-1")
    peer = peers.LdaPeer(windows=(24,), steps=(4,), votes=(5, 15)).fit([train])
    assert peer.vote in (5, 15) and peer.spec["window"] == 24
    assert len(peer.tried) == 2 and {t["votes"] for t in peer.tried} == {5, 15}
    cmd, fr = peer.commands(test)
    assert cmd.shape == (len(fr),) and set(np.unique(cmd)) <= {0, 1}
    m = ev.score(cmd, fr.labels, fr.t_s)
    assert m["n_events"] > 0 and m["n_correct"] > 0  # a real peer, not a constant


def test_paper_pipeline_is_the_envelope_and_fifty_trees() -> None:
    train, _ = evidence.within_split(evidence.DATA / "78945-1")
    tr = peers.paper_pipeline([train], seed=0)
    assert tr.spec["kind"] == "envelope" and tr.spec["window"] == 40
    assert len(tr.model.estimators_) == peers.PAPER_TREES
    assert tr.model.n_features_in_ == 8
    assert tr.choice.point.events > 0 and tr.l_open + tr.l_close >= 1000


def test_donning_split_calibrates_on_the_first_cycles_and_tests_the_rest() -> None:
    cal, test = evidence.donning_split(evidence.DATA / "21547-2")
    assert cal.rec.span_s == pytest.approx(evidence.CAL_REST_S + 2 * evidence.CAL_CYCLE_S,
                                           abs=0.05)
    labels = ev.session_frames(test).labels
    events = int(np.sum(np.diff(labels) != 0))
    assert events == 10  # the extension file's changes after its first cycle, and the join
    c = th.cycles(ev.session_frames(cal).labels, ev.session_frames(cal).instruction)
    assert [u.kind for u in c] == ["open", "close"]  # one open and one close to calibrate


def test_emg_onset_is_measured_from_the_signal() -> None:
    on = evidence.onsets_ms(evidence.DATA / "45612-1")
    assert len(on) == 11 and 100 < float(np.median(on)) < 600  # after the cue
