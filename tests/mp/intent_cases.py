from fakeboard import LCG, raises

from core import intent
from core.features import RawEnvelope


def _median2(values):
    s = sorted(values)
    n = len(s)
    return 2 * s[n // 2] if n & 1 else s[n // 2 - 1] + s[n // 2]


def test_median_matches_sorting_reference():
    rng = LCG(3)
    for size in (1, 2, 5, 25, 26):
        f = intent.MedianFilter(size)
        hist = []
        for _ in range(300):
            v = rng.next(1001)
            f.push(v)
            hist.append(v)
            assert f.median2() == _median2(hist[-size:])


def test_median_of_complement_is_complement_of_median():
    rng = LCG(11)
    for size in (4, 25):
        po = intent.MedianFilter(size)
        pc = intent.MedianFilter(size)
        for _ in range(200):
            v = rng.next(1001)
            po.push(v)
            pc.push(intent.Q - v)
            assert pc.median2() == 2 * intent.Q - po.median2()


def test_thresholds_hold_between_and_close_wins_overlap():
    th = intent.Thresholds(600, 600)
    assert th.decide(2 * 700, intent.CLOSE) == intent.OPEN
    assert th.decide(2 * 300, intent.OPEN) == intent.CLOSE
    assert th.decide(2 * 500, intent.OPEN) == intent.OPEN  # hold
    assert th.decide(2 * 500, intent.CLOSE) == intent.CLOSE
    assert th.decide(2 * 600, intent.CLOSE) == intent.OPEN  # >= is inclusive
    overlap = intent.Thresholds(400, 400)
    assert overlap.decide(2 * 500, intent.OPEN) == intent.CLOSE
    raises(ValueError, intent.Thresholds, 1200, 500)


def test_intent_holds_close_until_window_full():
    it = intent.Intent(intent.Classifier(lambda x: [0.0, 1.0], 1), 5, 600, 600)
    cmds = [it.step([0] * 8) for _ in range(6)]
    assert cmds == [0, 0, 0, 0, 1, 1]
    assert it.p_open == 1000


def test_classifier_rounds_and_clamps():
    c = intent.Classifier(lambda x: [x[0], 1.0 - x[0]], 0)
    assert c.p_open([0.6004]) == 600
    assert c.p_open([0.6006]) == 601
    assert c.p_open([1.2]) == 1000
    assert c.p_open([-0.1]) == 0


def test_median_rejects_spike():
    it = intent.Intent(intent.Classifier(lambda x: [1.0 - x[0], x[0]], 1), 5, 600, 600)
    seq = [0.0] * 5 + [1.0, 1.0] + [0.0] * 5
    assert [it.step([p]) for p in seq] == [0] * 12


def test_window_frames():
    assert intent.window_frames(0.5, 50) == 25
    assert intent.window_frames(0.0, 50) == 1


def test_envelope_is_windowed_abs_sum_every_fourth_sample():
    rng = LCG(5)
    env = RawEnvelope(8)
    hist = []
    emitted = 0
    for i in range(100):
        s = [rng.next(256) - 128 for _ in range(8)]
        hist.append(s)
        new = env.push(s)
        assert new == (i >= 7 and (i + 1) % 4 == 0)
        if new:
            emitted += 1
            for c in range(8):
                assert env.frame[c] == sum(abs(r[c]) for r in hist[-8:])
    assert emitted == 24
    raises(ValueError, RawEnvelope, 2)
