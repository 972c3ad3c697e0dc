"""Emulated subjects (hil/subjects.py): calibration against the real myo-readings
recordings, determinism, output modes, and each modelled effect in the right direction.

The calibration tests compare healthy reference subjects (all MAS 0) with the real
participants (no stroke): the stroke-specific effects cannot be checked against these
files and are only tested for direction. No test looks at classifier accuracy.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil import calibration as C
from hil import subjects as S
from host.datasets import CLOSE, EMG_MODE_ENVELOPE, EMG_MODE_RAW, OPEN, RELAX

needs_data = pytest.mark.skipif(not C.DATA.is_dir(), reason="myo-readings data not present")

RATE = int(S.RAW_RATE_HZ)


# ----------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def real_sessions() -> dict[str, C.Session]:
    return C.real_sessions()


@pytest.fixture(scope="module")
def real(real_sessions: dict[str, C.Session]) -> list[C.SessionStats]:
    return C.all_stats(real_sessions)


@pytest.fixture(scope="module")
def gen() -> list[C.SessionStats]:
    """4 healthy reference subjects x 3 donnings, the real dataset's protocol."""
    return C.all_stats(C.synthetic_population())


def rms(x: np.ndarray) -> np.ndarray:
    return C.channel_rms(x)


def blocks(*parts: tuple[int, float]) -> np.ndarray:
    """Timeline from (intent, seconds) blocks at 200 Hz."""
    return np.concatenate([np.full(int(round(sec * RATE)), v) for v, sec in parts])


def twin(
    subject: S.SubjectParams, flex: int, ext: int = 0, finger: int | None = None
) -> S.SubjectParams:
    """Same seed (same patterns, gains, floor), different MAS scores."""
    fl = (flex, flex, flex if finger is None else finger)
    return S.make_subject("T", subject.age, (ext, ext, ext), fl, subject.seed)


BASE = S.make_subject("X", 55, (0, 0, 0), (0, 0, 0), seed=11)


# -------------------------------------------------------------- calibration vs real


@needs_data
def test_direct_constants_are_what_the_data_says(
    real_sessions: dict[str, C.Session],
) -> None:
    """The module's calibrated constants equal a re-measurement (to their rounding):
    nobody hand-tuned them. (The simulation-based ones: `python -m hil.calibration`.)"""
    fit = C.fit_population(real_sessions, simulate=False)
    for name, measured in fit.items():
        if name.startswith("_"):
            continue
        mine = np.atleast_1d(np.asarray(getattr(S, name), dtype=float))
        got = np.atleast_1d(np.asarray(measured, dtype=float))
        assert np.allclose(mine, got, rtol=0.02, atol=0.006), (name, mine, got)


@needs_data
@pytest.mark.parametrize("field", ["rest_rms", "open_rms", "close_rms"])
def test_rms_quantiles_within_real_participants(
    real: list[C.SessionStats], gen: list[C.SessionStats], field: str
) -> None:
    """Per-channel RMS (rest file; steady wrist extension; steady fist), quantiles 10/50/90
    over channels and sessions: inside the range the four real participants span."""
    lo, hi = C.participant_range(real, field)
    q = C.pooled_rms_quantiles(gen, field)
    assert np.all(q >= lo) and np.all(q <= hi), (field, q, lo, hi)


@needs_data
def test_gesture_to_rest_ratio_within_real_range(
    real: list[C.SessionStats], gen: list[C.SessionStats]
) -> None:
    r = [s.ratio for s in real]
    g = float(np.median([s.ratio for s in gen]))
    assert min(r) <= g <= max(r), (g, min(r), max(r))


@needs_data
def test_autocorrelation_matches_real(
    real: list[C.SessionStats], gen: list[C.SessionStats]
) -> None:
    """Lag-1/lag-2 autocorrelation of steady gestures: pooled median within 0.03 of the
    real one, and every generated session inside the real sessions' range."""
    ra = np.array([s.acf_gesture for s in real])
    ga = np.array([s.acf_gesture for s in gen])
    assert np.all(np.abs(np.median(ga, axis=0) - np.median(ra, axis=0)) <= 0.03), (
        np.median(ga, axis=0),
        np.median(ra, axis=0),
    )
    assert np.all(ga >= ra.min(axis=0)) and np.all(ga <= ra.max(axis=0))
    rest_real = [s.acf_rest[0] for s in real]
    assert min(rest_real) <= np.median([s.acf_rest[0] for s in gen]) <= max(rest_real)


@needs_data
def test_tails_within_real_range(real: list[C.SessionStats], gen: list[C.SessionStats]) -> None:
    k = [s.kurtosis for s in real]
    assert min(k) <= np.median([s.kurtosis for s in gen]) <= max(k)


@needs_data
@pytest.mark.parametrize("field", ["raw_corr", "env_corr"])
def test_channel_correlation_close_to_real(
    real: list[C.SessionStats], gen: list[C.SessionStats], field: str
) -> None:
    """8x8 correlation of the raw signal and of the firmware envelopes: the median
    distance from a generated session to the real ones is no larger than the upper
    quartile of the distances between sessions of two different real participants."""
    between = C.between_participant_distances(real, field)
    cross = C.cross_distances(gen, real, field)
    assert np.median(cross) <= np.quantile(between, 0.75), (
        np.median(cross),
        np.quantile(between, [0.5, 0.75]),
    )


@needs_data
def test_adjacent_raw_correlation_within_real_range(
    real: list[C.SessionStats], gen: list[C.SessionStats]
) -> None:
    r = [C.corr_by_distance(s.raw_corr)[1] for s in real]
    g = float(np.median([C.corr_by_distance(s.raw_corr)[1] for s in gen]))
    assert min(r) <= g <= max(r)


@needs_data
@pytest.mark.parametrize("field", ["clip_open", "clip_close"])
def test_clipping_rate_within_real_range(
    real: list[C.SessionStats], gen: list[C.SessionStats], field: str
) -> None:
    r = np.array([getattr(s, field) for s in real])
    g = np.array([getattr(s, field) for s in gen])
    assert r.min() <= np.median(g) <= r.max()
    assert g.max() <= r.max()


@needs_data
def test_firmware_envelope_distribution_within_real_range(
    real: list[C.SessionStats], gen: list[C.SessionStats]
) -> None:
    """Quantiles of `features.raw_to_frames` values (rest file; steady gestures)."""
    for field, qs in (("env_rest", (1,)), ("env_gesture", (1, 2))):
        r = np.array([getattr(s, field) for s in real])
        g = np.median(np.array([getattr(s, field) for s in gen]), axis=0)
        for i in qs:
            assert r[:, i].min() <= g[i] <= r[:, i].max(), (field, i, g[i])


@needs_data
def test_onset_and_release_delays_within_real_range(
    real: list[C.SessionStats], gen: list[C.SessionStats]
) -> None:
    for field in ("onset_s", "release_s"):
        r = [getattr(s, field) for s in real]
        assert min(r) <= np.median([getattr(s, field) for s in gen]) <= max(r), field


def test_statistics_can_tell_a_bad_generator_apart() -> None:
    """The criteria have teeth: white, uncorrelated, unscaled noise fails them."""
    rng = np.random.default_rng(0)
    tl = C.protocol_timeline(OPEN)
    good = S.generate(S.healthy(0), tl, mode=EMG_MODE_RAW, seed=1)
    bad = np.clip(np.round(rng.normal(0.0, 60.0, good.shape)), -128, 127).astype(int)
    runs = C.steady_runs(tl)
    assert abs(C.autocorr(bad, runs)[0]) < 0.02 < abs(C.autocorr(good, runs)[0])
    assert C.clip_rate(bad) > 0.03 > C.clip_rate(good)
    assert C.corr_by_distance(C.corr_matrix(bad))[1] < 0.05


# ---------------------------------------------------------------- subjects, modes


def test_paper_subjects_take_the_table() -> None:
    subs = S.subjects()
    assert list(subs) == ["A", "B", "C", "D"]
    assert (subs["A"].age, subs["A"].mas_extensor, subs["A"].mas_flexor) == (
        60,
        (2, 1, 1),
        (2, 2, 2),
    )
    assert (subs["B"].age, subs["B"].mas_extensor, subs["B"].mas_flexor) == (
        39,
        (1, 0, 0),
        (2, 3, 3),
    )
    assert (subs["C"].age, subs["C"].mas_extensor, subs["C"].mas_flexor) == (
        80,
        (0, 0, 1),
        (1, 0, 2),
    )
    assert (subs["D"].age, subs["D"].mas_extensor, subs["D"].mas_flexor) == (
        66,
        (2, 0, 0),
        (2, 2, 1),
    )
    assert subs == S.subjects()  # fixed seeds
    # B has the highest flexor scores: most tone, co-activation and finger stretch reflex
    b = subs["B"]
    for other in ("A", "C", "D"):
        assert b.tone_flexor > subs[other].tone_flexor
        assert b.coactivation > subs[other].coactivation
        assert b.reflex_position > subs[other].reflex_position
    assert subs["A"].spasticity == pytest.approx(10 / 24)


def test_raw_mode_dtype_range_rate() -> None:
    tl = blocks((RELAX, 1), (OPEN, 2), (CLOSE, 2))
    x = S.generate(S.subjects()["A"], tl, mode=EMG_MODE_RAW, seed=0)
    assert x.shape == (len(tl), 8) and x.dtype == np.int32
    assert x.min() >= -128 and x.max() <= 127
    assert S.SubjectStream(S.subjects()["A"], mode=EMG_MODE_RAW, seed=0).rate_hz == 200.0


def test_envelope_mode_dtype_rate_and_scale() -> None:
    """Mode 0x01: uint16 at 50 Hz, one frame per timeline entry, on the firmware's raw
    feature scale (sum of |x| over 40 samples) as documented."""
    tl_raw = blocks((RELAX, 2), (OPEN, 4), (RELAX, 2))
    tl_env = tl_raw[:: S.DECIMATION]
    env = S.generate(BASE, tl_env, mode=EMG_MODE_ENVELOPE, seed=3)
    assert env.shape == (len(tl_env), 8) and env.dtype == np.uint16
    assert S.SubjectStream(BASE, mode=EMG_MODE_ENVELOPE, seed=0).rate_hz == 50.0
    raw = S.generate(BASE, tl_raw, mode=EMG_MODE_RAW, seed=4)
    frames, last = C.envelope_frames(raw)
    on_env = env[(tl_env == OPEN)].astype(float).mean()
    on_raw = frames[tl_raw[last] == OPEN].mean()
    assert 0.75 < on_env / on_raw < 1.33


def test_determinism_and_chunking() -> None:
    subj = S.subjects()["B"]
    tl = blocks((RELAX, 1), (OPEN, 2), (RELAX, 1), (CLOSE, 2))
    tendon = np.clip(np.linspace(-1, 2, len(tl)), 0, 1)
    a = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=5, tendon_state=tendon)
    b = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=5, tendon_state=tendon)
    c = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=6, tendon_state=tendon)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    st = S.SubjectStream(subj, mode=EMG_MODE_RAW, seed=5)
    cuts = [0, 1, 333, 700, 1501, len(tl)]
    parts = [st.generate(tl[i:j], tendon[i:j]) for i, j in zip(cuts[:-1], cuts[1:], strict=True)]
    assert np.array_equal(np.vstack(parts), a)
    tl_env = tl[::4]
    e = S.generate(subj, tl_env, mode=EMG_MODE_ENVELOPE, seed=5)
    st = S.SubjectStream(subj, mode=EMG_MODE_ENVELOPE, seed=5)
    assert np.array_equal(np.vstack([st.generate(tl_env[:101]), st.generate(tl_env[101:])]), e)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError):
        S.generate(BASE, [0, 1, 3], mode=EMG_MODE_RAW, seed=0)
    with pytest.raises(ValueError):
        S.generate(BASE, [0, 1, 2], mode=0x02, seed=0)
    with pytest.raises(ValueError):
        S.generate(BASE, [0, 1, 2], mode=EMG_MODE_RAW, seed=0, tendon_state=[0, 1])
    with pytest.raises(ValueError):
        S.generate(BASE, [0, 1, 2], mode=EMG_MODE_RAW, seed=0, arm_lifted=[0, 2, 0])
    with pytest.raises(ValueError):
        S.make_subject("Z", 50, (0, 0, 5), (0, 0, 0), 1)


# ----------------------------------------------------------------------- effects


def test_spasticity_raises_relaxed_activity() -> None:
    tl = blocks((RELAX, 10))
    flex_ch = np.argsort(BASE.flex_pattern)[-3:]
    levels = []
    for m in (0, 2, 4):
        x = S.generate(twin(BASE, m), tl, mode=EMG_MODE_RAW, seed=2)
        levels.append(rms(x)[flex_ch].mean())
    assert levels[0] < levels[1] < levels[2]
    assert levels[1] > 2 * levels[0]
    # the paper's subjects relax with more activity than their MAS-0 twins
    for subj in S.subjects().values():
        x = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=2)
        x0 = S.generate(twin(subj, 0), tl, mode=EMG_MODE_RAW, seed=2)
        assert rms(x).mean() > 1.5 * rms(x0).mean(), subj.id


def test_coactivation_raises_flexor_channels_during_open() -> None:
    base = replace(BASE, tone_flexor=0.0, tone_extensor=0.0)
    tl = blocks((RELAX, 2), (OPEN, 8))
    hold = slice(4 * RATE, 10 * RATE)
    flex_only = np.argsort(np.asarray(base.flex_pattern) / np.asarray(base.ext_pattern))[-2:]
    x0 = S.generate(replace(base, coactivation=0.0), tl, mode=EMG_MODE_RAW, seed=3)
    x1 = S.generate(replace(base, coactivation=0.6), tl, mode=EMG_MODE_RAW, seed=3)
    assert rms(x1[hold])[flex_only].mean() > 1.5 * rms(x0[hold])[flex_only].mean()
    assert S.make_subject("Y", 50, (0, 0, 0), (3, 3, 3), 1).coactivation > 0.0


def test_rotation_permutes_the_pattern() -> None:
    p = np.asarray(BASE.ext_pattern)
    assert np.allclose(S.rotate_pattern(p, 1), np.roll(p, 1))
    assert np.allclose(S.rotate_pattern(p, -3), np.roll(p, -3))
    assert np.allclose(S.rotate_pattern(p, 8), p)
    half = S.rotate_pattern(p, 0.5)
    assert np.allclose(half, (p + np.roll(p, 1)) / 2)
    tl = blocks((OPEN, 6))
    x0 = S.generate(BASE, tl, mode=EMG_MODE_RAW, seed=4)
    x2 = S.generate(BASE, tl, mode=EMG_MODE_RAW, seed=4, rotation=2.0)
    r0, r2 = rms(x0[RATE:]), rms(x2[RATE:])
    assert np.argmax(r2) == (np.argmax(r0) + 2) % 8
    assert np.corrcoef(np.roll(r0, 2), r2)[0, 1] > 0.9
    assert np.corrcoef(r0, r2)[0, 1] < 0.9


def test_tendon_retracted_shifts_the_open_pattern() -> None:
    base = replace(BASE, reflex_position=0.0, reflex_velocity=0.0, coactivation=0.0)
    tl = blocks((OPEN, 8))
    ext = S.generate(base, tl, mode=EMG_MODE_RAW, seed=5, tendon_state=np.zeros(len(tl)))
    ret = S.generate(base, tl, mode=EMG_MODE_RAW, seed=5, tendon_state=np.ones(len(tl)))
    pe, pr = rms(ext[RATE:]), rms(ret[RATE:])
    cos = pe @ pr / np.linalg.norm(pe) / np.linalg.norm(pr)
    assert cos < 0.97
    # the direction of the shift follows the subject's retracted pattern
    expect = np.asarray(base.ext_pattern_retracted) - np.asarray(base.ext_pattern)
    assert np.corrcoef(pr / pr.sum() - pe / pe.sum(), expect)[0, 1] > 0.5


def test_tendon_retracted_adds_flexor_stretch_reflex() -> None:
    """Relaxing with the hand held open: more flexor activity, in proportion to the
    finger-flexor MAS; none without finger-flexor spasticity."""
    tl = blocks((RELAX, 8))
    tendon = np.clip(np.arange(len(tl)) / (2 * RATE) - 1, 0, 1)  # retracts over 2..4 s
    flex_ch = np.argsort(BASE.flex_pattern)[-3:]
    hold = slice(5 * RATE, 8 * RATE)

    def gain(finger: int) -> float:
        subj = replace(twin(BASE, 0, finger=finger), tone_flexor=0.0)
        a = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=6, tendon_state=tendon)
        b = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=6)
        return float(rms(a[hold])[flex_ch].mean() / rms(b[hold])[flex_ch].mean())

    g0, g2, g4 = gain(0), gain(2), gain(4)
    assert g0 == pytest.approx(1.0, abs=0.05)
    assert 1.3 < g2 < g4


def test_arm_lifted_adds_the_proximal_confound() -> None:
    tl = blocks((RELAX, 8))
    lifted = np.zeros(len(tl))
    lifted[3 * RATE :] = 1.0
    subj = twin(BASE, 2)
    x0 = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=7)
    x1 = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=7, arm_lifted=lifted)
    after = slice(4 * RATE, 8 * RATE)
    before = slice(0, 3 * RATE)
    assert np.array_equal(x0[before], x1[before])
    prox_ch = np.argsort(subj.prox_pattern)[-2:]
    assert rms(x1[after])[prox_ch].mean() > 1.3 * rms(x0[after])[prox_ch].mean()
    # the stroke synergy adds flexor activity with the elbow-flexor MAS
    flex_ch = np.argsort(np.asarray(subj.flex_pattern) / np.asarray(subj.prox_pattern))[-2:]
    x2 = S.generate(
        replace(subj, lift_synergy=0.0), tl, mode=EMG_MODE_RAW, seed=7, arm_lifted=lifted
    )
    assert rms(x1[after])[flex_ch].mean() > 1.2 * rms(x2[after])[flex_ch].mean()


def test_fatigue_lowers_open_amplitude_and_recovers() -> None:
    subj = replace(BASE, fatigue_tau_s=60.0)
    ext_ch = np.argsort(subj.ext_pattern)[-3:]
    tl = blocks((OPEN, 150), (RELAX, 120), (OPEN, 20))[:: S.DECIMATION]
    st = S.SubjectStream(subj, mode=EMG_MODE_ENVELOPE, seed=8)
    env = st.generate(tl).astype(float)[:, ext_ch].mean(axis=1)
    r = int(S.ENVELOPE_RATE_HZ)
    early, late = env[5 * r : 25 * r].mean(), env[130 * r : 150 * r].mean()
    again = env[275 * r : 290 * r].mean()
    assert late < 0.8 * early
    assert again > late * 1.1
    # the decline is fatigue, not drift: with no fatigue depth it stays level
    st0 = S.SubjectStream(replace(subj, fatigue_depth=0.0), mode=EMG_MODE_ENVELOPE, seed=8)
    env0 = st0.generate(tl).astype(float)[:, ext_ch].mean(axis=1)
    assert env0[130 * r : 150 * r].mean() > 0.9 * env0[5 * r : 25 * r].mean()


def test_reaction_delay_shifts_onset_after_the_cue() -> None:
    tl = blocks((RELAX, 5), (OPEN, 5), (RELAX, 5), (OPEN, 5), (RELAX, 5), (OPEN, 5))

    def onsets(delay: float) -> np.ndarray:
        subj = replace(BASE, reaction_median_s=delay, reaction_log_sd=0.01)
        x = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=9)
        return C.transition_delays(x, tl)

    fast, slow = onsets(0.1), onsets(0.6)
    assert len(fast) == len(slow) == 3
    assert np.all(np.abs((slow - fast) - 0.5) < 0.08), slow - fast
    # and the default stroke reaction is log-normal per cue: cues differ
    subj = S.subjects()["C"]
    delays = []
    for seed in range(3):
        x = S.generate(subj, tl, mode=EMG_MODE_RAW, seed=seed)
        delays.extend(C.transition_delays(x, tl).tolist())
    assert np.std(delays) > 0.02
