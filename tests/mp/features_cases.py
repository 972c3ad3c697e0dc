"""core.features: known answers worked out by hand from the definitions (docstring of
core/features.py), the refresh step, mode 0x01 features, and the spec the manifest
carries. Runs under CPython and MicroPython."""
from fakeboard import LCG, raises

from core import featspec
from core.features import FrameTD, FrameValues, RawEnvelope, RawTD

# channel 0 only; every other channel stays 0
STREAM = (3, -1, 4, 4, -2, 0, 0, 1)


def _one(v):
    return [v, 0, 0, 0, 0, 0, 0, 0]


def _block(frame, b):
    return frame[8 * b]


def test_td_known_answers_by_hand():
    # window 4, deadband 2. Per sample (|x|, |dx|, zero crossing, slope-sign change at
    # the previous sample):
    #   3: 3 3 0 0   -1: 1 4 1 1   4: 4 5 1 1   4: 4 0 0 0   -> MAV 12 WL 12 ZC 2 SSC 2
    #  -2: 2 6 1 0    0: 0 2 0 1   0: 0 0 0 0   1: 1 1 0 0   -> MAV  3 WL  9 ZC 1 SSC 1
    td = RawTD(4, 2)
    got = []
    for i, v in enumerate(STREAM):
        if td.push(_one(v)):
            got.append((i, [_block(td.frame, b) for b in range(4)]))
    assert got == [(3, [12, 12, 2, 2]), (7, [3, 9, 1, 1])]
    assert all(td.frame[k] == 0 for k in range(32) if k % 8)  # silent channels


def test_td_deadband_keeps_small_wiggles_out():
    for deadband, zc in ((2, 2), (3, 0)):
        td = RawTD(4, deadband)
        for v in (1, -1, 1, 0):  # |dx| = 1, 2, 2, 1: two sign changes of size 2
            td.push(_one(v))
        assert td.frame[16] == zc, (deadband, td.frame[16])


def test_td_matches_its_definition_on_random_streams():
    rng = LCG(11)
    w, t = 12, 3
    td = RawTD(w, t)
    xs = []
    for i in range(200):
        s = [rng.next(256) - 128 for _ in range(8)]
        xs.append(s)
        if not td.push(s):
            continue
        for c in range(8):
            x = [0, 0] + [r[c] for r in xs]  # two zeros before the stream
            lo = len(x) - w
            mav = sum(abs(x[k]) for k in range(lo, len(x)))
            wl = sum(abs(x[k] - x[k - 1]) for k in range(lo, len(x)))
            zc = sum(1 for k in range(lo, len(x))
                     if x[k] * x[k - 1] < 0 and abs(x[k] - x[k - 1]) >= t)
            ssc = sum(1 for k in range(lo, len(x))
                      if (x[k - 1] - x[k - 2]) * (x[k - 1] - x[k]) > 0
                      and (abs(x[k - 1] - x[k - 2]) >= t or abs(x[k - 1] - x[k]) >= t))
            assert [td.frame[c], td.frame[8 + c], td.frame[16 + c], td.frame[24 + c]] == \
                [mav, wl, zc, ssc], (i, c)


def test_step_refreshes_the_vector_every_step_samples_and_holds_it_between():
    a = RawTD(8, 2, 4)
    b = RawTD(8, 2, 8)
    rng = LCG(2)
    fresh = []
    for _ in range(64):
        s = [rng.next(256) - 128 for _ in range(8)]
        ea, eb = a.push(s), b.push(s)
        assert ea == eb  # frames every 4th sample either way: 50 Hz
        if ea:
            same = list(a.frame) == list(b.frame)
            fresh.append(same)
    # seen = 8 (first), 12 held, 16 fresh, 20 held, ..., 64 fresh: 15 frames
    assert fresh == [k % 2 == 0 for k in range(15)]
    raises(ValueError, RawTD, 8, 2, 6)
    raises(ValueError, RawEnvelope, 40, 3)


def test_frame_td_known_answers():
    f = FrameTD(3)
    out = []
    for v in (10, 14, 11, 20):
        if f.push(_one(v)):
            out.append([f.frame[0], f.frame[8], f.frame[16]])
    assert out == [[11, 35, 7], [20, 45, 16]]  # value, sum of 3, |steps| over them
    raises(ValueError, FrameTD, 1)
    raises(ValueError, FrameTD, 65)
    v = FrameValues()
    assert v.push(_one(7)) and v.frame[0] == 7


def test_features_saturate_at_the_forests_16_bits():
    """A calibrated donning's gains (samples up to 4 x 128) over a long window, or a long
    mode 0x01 window of large values, would pass 65535: the feature saturates there."""
    td = RawTD(255, 2, 4)
    for k in range(300):
        td.push(_one(512 if k % 2 else -512))
    assert _block(td.frame, 0) == 65535 and _block(td.frame, 1) == 65535
    assert _block(td.frame, 2) == 255 and _block(td.frame, 3) == 255  # counts stay exact
    f = FrameTD(10)
    for _ in range(12):
        f.push([60000] * 8)
    assert list(f.frame) == [60000] * 8 + [65535] * 8 + [0] * 8


def test_envelope_keeps_the_papers_definition():
    env = RawEnvelope(4)
    for v in STREAM[:4]:
        env.push(_one(v))
    assert env.frame[0] == 12


def test_spec_round_trip_and_refusals():
    for kind, mode in (("td", 3), ("envelope", 3), ("frame", 1), ("frame_td", 1)):
        s = featspec.spec(kind)
        ex = featspec.from_spec(s, mode)
        assert ex.n_features == s["n_features"] == featspec.n_features(kind)
    td = featspec.from_spec(featspec.spec("td", 16, 3, 8), 3)
    assert (td.window, td.deadband, td.step) == (16, 3, 8)
    old = {"emg_mode": 3, "rate_hz": 50, "channels": list(range(8)), "envelope_window": 30}
    assert featspec.from_spec(old, 3).window == 30  # packages from before kind/version
    bad = [
        (dict(featspec.spec("td"), version=1), "v1"),
        (dict(featspec.spec("td"), kind="wavelet"), "wavelet"),
        (dict(featspec.spec("td"), n_features=8), "makes 32"),
        (dict(featspec.spec("td"), window=300), "4..255"),
        (dict(featspec.spec("td"), emg_mode=1), "EMG mode"),
        (featspec.spec("frame_td"), "EMG mode"),
        (dict(featspec.spec("td"), rate_hz=100), "100 Hz"),
        (dict(featspec.spec("envelope"), envelope_window=30), "differ"),
    ]
    for s, why in bad:
        try:
            featspec.from_spec(s, 3)
        except ValueError as e:
            assert why in str(e), (why, str(e))
        else:
            raise AssertionError("accepted %r" % (s,))
