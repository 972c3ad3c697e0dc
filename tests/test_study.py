"""The clinic session's parts: the emulated subject as an armband, the guided protocol
through the host link, pick-and-place judged on the plant."""

from __future__ import annotations

import numpy as np
import pytest

from core import myo
from hil import study
from hil.plant import Plant, PlantParams
from hil.subjects import SubjectStream, subjects
from host import labels as lb
from host import session as sess
from host.datasets import CLOSE, OPEN, RELAX


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    from host.flash import build_image
    return build_image("emu", tmp_path_factory.mktemp("img") / "img")


def test_subject_source_is_the_generator_at_the_armbands_timing():
    subj = subjects()["B"]
    screen = study.Screen()
    screen.cue_at = lambda t: OPEN if t >= 1_000_000 else RELAX
    plant = Plant(PlantParams(), seed=0)
    src = study.SubjectSource(SubjectStream(subj, mode=myo.EMG_RAW, seed=5), screen, plant,
                              20.0)
    src.start(0, myo.EMG_RAW)
    notes = src.due(2_000_000)
    assert len(notes) == 2_000_000 // 10_000  # 100 notifications a second, 2 samples each
    assert [c for _, c, _ in notes[:8]] == [0, 1, 2, 3, 0, 1, 2, 3]
    a, b = [0] * 8, [0] * 8
    rows = []
    for _, _, payload in notes:
        assert myo.decode_raw(payload, len(payload), a, b) == myo.OK
        rows += [list(a), list(b)]
    ref = SubjectStream(subj, mode=myo.EMG_RAW, seed=5).generate(
        np.where(np.arange(400) * 5000 >= 1_000_000, OPEN, RELAX))
    assert np.array_equal(np.array(rows), ref)
    assert np.std(ref[250:]) > 2 * np.std(ref[:150])  # opening is visible in the EMG


def test_guided_protocol_commands_the_tendon_and_labels_table1(tmp_path, image):
    s = study.Session(subjects()["C"], tmp_path, image, seed=1)
    path = s.record("table1", operate=True)
    rec = sess.read_session(path)
    assert rec.has_device and len(rec) > 200 * 40  # ~45 s at 200 Hz
    states = [lb.DEVICE_NAMES[int(d)] for d in rec.device]
    runs = [states[0]] + [b for a, b in zip(states, states[1:], strict=False) if a != b]
    assert runs[:4] == ["extended", "retracting", "retracted", "extending"]
    ins = rec.instruction
    t = rec.rec.t_s
    retracting = np.asarray(rec.device) == lb.RETRACTING
    # the tendon moves only while the subject is told to keep opening
    assert set(ins[retracting].tolist()) <= {OPEN}
    assert rec.position_mm.max() > 0.9 * study.STROKE_MM
    first_retract = t[retracting][0]
    phases = study.protocol.table1()
    start_retract = study.PROTOCOL_START_US / 1e6 + sum(p.seconds for p in phases[:2])
    assert 0.0 <= first_retract - start_retract <= 0.1  # on the device clock, not the host's
    labels, scheme = lb.label(ins, rec.device)
    assert scheme == "table1" and set(np.unique(labels)) == {0, 1}  # no relax in motion


def test_cues_only_protocol_has_no_device_state(tmp_path, image):
    s = study.Session(subjects()["D"], tmp_path, image, seed=2)
    rec = sess.read_session(s.record("cues", operate=False))
    assert not rec.has_device
    assert set(np.unique(rec.instruction)) == {RELAX, OPEN, CLOSE}
    assert np.isnan(rec.position_mm).all()


def test_pick_and_place_is_judged_on_the_plant(tmp_path, image):
    """Button control opens the hand for every grasp; with nobody pressing and no model
    nothing opens, and every attempt fails for that reason."""
    s = study.Session(subjects()["A"], tmp_path, image, seed=3)
    ok = s.pick_and_place(None, attempts=3, button=True)
    assert ok["success"] == 3 and ok["reasons"] == ["ok"] * 3
    assert 20.0 < ok["peak_force_n"] < 80.0
    none = s.pick_and_place(None, attempts=2, button=False)
    assert none["success"] == 0
    assert set(none["reasons"]) == {"hand not open wide enough to take the object"}
