"""Emulated stroke subjects: a parametric generator from an intent timeline to Myo EMG.

The generator turns a per-sample intent timeline (:data:`host.datasets.RELAX`, ``OPEN``,
``CLOSE``) into what the armband would send, in either EMG mode:

* mode ``0x03`` (raw): ``(n, 8)`` int32 values in -128..127 at 200 Hz (int32, as
  :class:`host.datasets.Recording` holds them; int8 would overflow on ``-x``);
* mode ``0x01`` (envelope): ``(n, 8)`` uint16 values at 50 Hz.

Signal model, per ring electrode ``c`` and 200 Hz sample ``t``::

    x_c(t) = a_c(t) * m_c(t) * z_c(t) + sigma_w * w_c(t) + DC_OFFSET
    a_c(t)^2 = (j_rest(t) floor_c)^2 + (A_ext(t) P_ext,c(t))^2
               + (A_flex(t) P_flex,c(t))^2 + (A_prox(t) p_prox,c)^2

``z`` is unit-variance band-limited noise (white noise through the subject's 3-tap FIR,
then mixed across electrodes by the square root of a circulant correlation matrix), ``m``
a fast log-normal scale mixture (surface EMG is super-Gaussian), ``w`` white electronic
noise, ``j_*`` slow log-normal AR(1) jitters. Raw mode rounds and clips to the armband's
int8; the envelope mode is an assumption (:data:`ENVELOPE_GAIN`). The amplitudes come
from the subject's effort, which follows each cue after a log-normal reaction delay,
starts every repetition with a decaying overshoot, bursts in the antagonist when letting
go, passes a first-order activation filter and fatigues:

* ``A_ext``  = open_gain * (open effort * (1 - depth * F) * j_ext + extensor tone * j_tone);
  ``P_ext`` blends ``ext_pattern`` (tendon extended) into ``ext_pattern_retracted`` with
  the tendon state (the paper's reason for Table I), times per-repetition factors;
* ``A_flex`` = close_gain * (close effort * j_flex + co-activation * open effort
  * (1 - depth * F) * j_flex + (flexor tone + stretch reflex(tendon position, stretch
  velocity)) * j_tone + synergy * arm lifted * j_prox);
* ``A_prox`` = close_gain * lift_gain * arm lifted * j_prox (elbow-extension confound).

Calibrated and assumed: the constants in the "calibrated" block (noise, DC, spectral
shape, channel correlation, tails, amplitude and pattern distributions, jitters,
per-repetition variability, onset overshoot, release burst, healthy delays, re-donning
rotation) were fitted once to the pooled myo-readings recordings by
``python -m hil.calibration``, which re-measures and prints them next to these values.
Those recordings are of participants without a stroke doing rest / wrist extension /
fist. The stroke-specific effects (relaxed tone, co-activation, stretch reflex, tendon
pattern shift, arm-lift synergy and proximal pattern, the stroke reaction delay, fatigue)
are modelled on top with the constants in the "assumed" block: they cannot be calibrated
from those files. See ``docs/subjects.md``.

Subjects A to D take age and MAS scores from the paper's demographic table; everything
else comes from the population distributions with a fixed seed per subject. They were not
tuned to make any result look good.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import lfilter  # scipy ships with scikit-learn, pinned in requirements

from host.datasets import CLOSE, EMG_MODE_ENVELOPE, EMG_MODE_RAW, OPEN, RELAX

N_CHANNELS = 8
RAW_RATE_HZ = 200.0
ENVELOPE_RATE_HZ = 50.0
DECIMATION = 4  # raw samples per envelope frame
ENVELOPE_WINDOW = 40  # raw samples per envelope value (the firmware's default, 200 ms)
INT8_MIN, INT8_MAX = -128, 127
UINT16_MAX = 0xFFFF
MAS_MAX = 4.0  # Modified Ashworth Scale 0..4 (the table has no 1+ scores)

# ----------------------------------------------------------------------------------------
# Calibrated population constants. Measured by `python -m hil.calibration` on the 12
# myo-readings sessions (4 participants x 3 donnings; files 0 = rest, 2 = wrist extension,
# 7 = fist, 200 Hz raw). "Steady" = gesture-labelled samples from 1 s after the label
# change to 0.25 s before the next one. Re-run the entry point after changing the data.
# ----------------------------------------------------------------------------------------

# Mean of every rest-file sample (the armband's int8 output sits below zero).
DC_OFFSET = -0.78
# White electronic noise: the 5th percentile of rest-file channel RMS, less quantisation.
WHITE_RMS = 1.24
# Per-electrode rest RMS (file 0, all channels of all sessions) is log-normal with this
# median and log-sd; the EMG-like part of the floor is what exceeds the white noise.
REST_RMS_MEDIAN = 2.51
REST_RMS_LOG_SD = 0.63
# Fast scale mixture (per channel and sample, log-normal sd): matches the steady-gesture
# kurtosis (median 4.10 over holds x channels with 10..40 counts RMS) in a simulation of
# the carrier with the slow jitter below (fixed point).
FAST_LOG_SD = 0.26
# 3-tap FIR of the carrier, solved per session so that, after the scale mixture's
# dilution, its lag-1/lag-2 autocorrelations equal the session's steady-gesture values
# (medians over sessions -0.27, -0.05): median taps, and the sd of taps 1 and 2 over sessions
# (the between-subject spread of the spectral shape).
CARRIER_TAPS = (1.0, -0.353, -0.059)
CARRIER_TAPS_SD = (0.023, 0.056)
# Carrier correlation between electrodes 0..4 apart around the ring: the median steady-
# gesture raw correlation by circular distance, undiluted by the fast mixture; subjects
# scale distances 1..4 by a log-normal factor with the sessions' log-sd of the adjacent
# correlation (arm size and fit make volume conduction differ between people).
CARRIER_CORR_BY_DISTANCE = (1.0, 0.452, 0.163, 0.102, 0.116)
CARRIER_CORR_LOG_SD = 0.36
# Voluntary hold amplitude (RMS counts at the pattern's peak electrode, floor removed),
# log-normal over the 12 sessions: wrist extension for open, fist for close; the steady-
# window values divided by the onset overshoot's RMS factor there (1.19), see OVERSHOOT.
OPEN_GAIN_MEDIAN = 42.4
OPEN_GAIN_LOG_SD = 0.48
CLOSE_GAIN_MEDIAN = 33.8
CLOSE_GAIN_LOG_SD = 0.55
# Spatial pattern shape p(theta) = base + (1 - base) exp(kappa (cos(theta - centre) - 1)),
# theta in radians around the ring; least-squares fit of the log active-RMS profiles.
EXT_KAPPA = 2.13
EXT_BASE = 0.084
FLEX_KAPPA = 0.75
FLEX_BASE = 0.0
# Residual log-sd of the individual profiles around the fitted shape: the per-subject,
# per-electrode perturbation.
PATTERN_LOG_SD = 0.42
# Fist centre relative to the wrist-extension centre, in electrodes (same sign in all 12
# sessions), and its spread across sessions.
FLEX_OFFSET = -1.93
FLEX_OFFSET_SD = 0.92
# Where the extension centre lands when the band is donned as the protocol says (LED to
# the back of the hand): range of the 12 measured centres, in electrodes.
EXT_CENTRE_RANGE = (-0.72, 2.05)
# Re-donning rotation: sd of the extension centre across a participant's sessions.
DONNING_ROTATION_SD = 0.18
# Slow common amplitude jitter of each muscle group (log-normal AR(1)): the log-envelope
# variance of steady holds in excess of what the carrier alone gives, and its time
# constant from the autocorrelation at 0.5 s.
JITTER_LOG_SD = 0.15
JITTER_TAU_S = 0.47
# Pattern variability between repetitions of a gesture (log-sd per electrode, a fresh
# draw at each start): spread of the per-hold log active RMS around the file's mean
# profile (after removing each hold's common scale), less the estimation noise the
# generator shows without it.
REPETITION_LOG_SD = 0.08
# Letting go of a fist is an active hand opening: the antagonist group bursts with effort
# RELEASE_BURST (and symmetrically flexors after a wrist extension), decaying with
# RELEASE_BURST_TAU_S (assumed). Amplitude fitted so that the RMS of the antagonist-specific
# electrode 0.2..1 s after the relax label, over its late-rest RMS, matches the real median.
RELEASE_BURST = 0.26
RELEASE_BURST_TAU_S = 0.4
# Slow common jitter of the rest floor (the dataset's "hibernation" rest has slight hand
# movements): excess log-envelope variance of the rest files over a steady floor (medians
# over sessions) and its time constant from the 1 s autocorrelation.
REST_JITTER_LOG_SD = 0.17
REST_JITTER_TAU_S = 1.38
# Healthy reaction delay (used by `healthy()` only): the real median onset delay after a
# label change less the generator's own onset delay with no reaction delay (envelope lag,
# activation). The myo-readings cues come every 5 s, so this includes anticipation.
HEALTHY_REACTION_MEDIAN_S = 0.245
# Relaxing takes longer than starting: the real median release delay (halfway down after a
# gesture-to-rest label change) less its onset delay, both against the generator's own.
RELEASE_EXTRA_S = 0.03
# Onset overshoot: effort starts at (1 + OVERSHOOT) x the hold level and decays with
# OVERSHOOT_TAU_S; fitted to the real median onset profile of the summed envelope divided
# by the generator's profile without overshoot. The gains above are hold levels.
OVERSHOOT = 1.01
OVERSHOOT_TAU_S = 1.28
# The onset burst recruits a slightly different pattern (fresh log-normal per-electrode
# factors per repetition, weighted by the burst's share of the effort): from the spread
# across electrodes of log(RMS 0.4..1.2 s / RMS 3..4.75 s after the label change), real
# against the generator without it.
ONSET_PATTERN_LOG_SD = 0.54

# ----------------------------------------------------------------------------------------
# Assumed constants: stroke-specific effects and dynamics the recordings cannot calibrate.
# Spasticity indices are MAS / 4 (0..1). Amplitudes are fractions of the subject's gain.
# ----------------------------------------------------------------------------------------

# Relaxed-state tone: flexor activity = TONE_FLEXOR * mean flexor MAS index * close_gain,
# extensor activity = TONE_EXTENSOR * mean extensor MAS index * open_gain.
TONE_FLEXOR = 0.6
TONE_EXTENSOR = 0.3
# Flexor co-activation while opening: fraction of close_gain per unit open effort.
COACT_GAIN = 0.8
# Stretch reflex of the finger flexors when the tendon opens the hand: tonic part per unit
# of tendon retraction and phasic part per unit/s of retraction velocity, both times the
# finger-flexor MAS index.
REFLEX_POSITION = 0.5
REFLEX_VELOCITY = 0.5
# Tendon-retracted pattern shift of the open pattern, in electrodes (sign per subject).
TENDON_SHIFT_RANGE = (0.3, 0.8)
TENDON_PATTERN_LOG_SD = 0.2
# Arm off the table: proximal pattern (elbow extensors / brachioradialis crosstalk) at
# LIFT_GAIN of close_gain, centred opposite the flexor centre and broad; flexor synergy
# LIFT_SYNERGY * elbow-flexor MAS index.
LIFT_GAIN = 0.3
LIFT_SYNERGY = 0.6
PROX_KAPPA = 0.8
PROX_BASE = 0.15
# Reaction delay to a cue: log-normal per cue, median and log-sd (90 % in 0.2..0.6 s).
REACTION_MEDIAN_S = 0.35
REACTION_LOG_SD = 0.3
# Muscle activation dynamics (first order, rise / decay).
ACTIVATION_TAU_UP_S = 0.05
ACTIVATION_TAU_DOWN_S = 0.10
# Fatigue of the open effort: state F in 0..1 rises with open effort (time constant
# FATIGUE_TAU_S / (1 + 2 * flexor index): straining against tone tires faster) and
# recovers at rest; open amplitude is scaled by 1 - FATIGUE_DEPTH * F.
FATIGUE_TAU_S = 300.0
RECOVERY_TAU_S = 60.0
FATIGUE_DEPTH = 0.5
# Mode 0x01 mapping (no mode-0x01 data on disk): value = ENVELOPE_GAIN * sum of
# |x - DC_OFFSET| over the last 40 raw samples of the unquantised, unclipped signal, i.e.
# the firmware's own raw-mode feature scale without the int8 clipping.
ENVELOPE_GAIN = 1.0

# Fixed seeds of the paper's subjects (the first ones chosen; never changed for results).
SUBJECT_SEEDS = {"A": 1, "B": 2, "C": 3, "D": 4}
# Paper, demographic table: age, MAS extensor (elbow, wrist, finger), MAS flexor.
PAPER_TABLE: dict[str, tuple[int, tuple[int, int, int], tuple[int, int, int]]] = {
    "A": (60, (2, 1, 1), (2, 2, 2)),
    "B": (39, (1, 0, 0), (2, 3, 3)),
    "C": (80, (0, 0, 1), (1, 0, 2)),
    "D": (66, (2, 0, 0), (2, 2, 1)),
}

Pattern = tuple[float, ...]


@dataclass(frozen=True)
class SubjectParams:
    """One emulated subject. Build with :func:`make_subject`; override with
    :func:`dataclasses.replace`.

    Patterns are 8 electrode weights (peak about 1) of the ring for the band as donned;
    :func:`generate` rotates them for a re-donning. Gains are RMS counts at the peak
    electrode for full effort; other amplitudes are fractions of a gain.
    """

    id: str
    age: int
    mas_extensor: tuple[int, int, int]  # elbow, wrist, finger
    mas_flexor: tuple[int, int, int]  # elbow, wrist, finger
    seed: int
    spasticity: float  # mean of the six MAS scores / 4
    flexor_spasticity: float  # mean flexor MAS / 4
    extensor_spasticity: float  # mean extensor MAS / 4
    ext_pattern: Pattern  # open, tendon extended
    ext_pattern_retracted: Pattern  # open, tendon retracted (hand stretched open)
    flex_pattern: Pattern
    prox_pattern: Pattern  # arm off the table
    floor_rms: Pattern  # EMG-like rest floor per electrode (counts), not rotated
    carrier_taps: tuple[float, float, float]  # spectral shape (3-tap FIR)
    carrier_corr: tuple[float, ...]  # carrier correlation by ring distance 0..4
    open_gain: float
    close_gain: float
    coactivation: float  # flexor activity per unit open effort (x close_gain)
    tone_flexor: float  # relaxed flexor tone (x close_gain)
    tone_extensor: float  # relaxed extensor tone (x open_gain)
    reflex_position: float  # flexor reflex per unit tendon retraction (x close_gain)
    reflex_velocity: float  # flexor reflex per unit/s retraction velocity (x close_gain)
    lift_gain: float  # proximal pattern when the arm is lifted (x close_gain)
    lift_synergy: float  # flexor synergy when the arm is lifted (x close_gain)
    reaction_median_s: float
    reaction_log_sd: float
    release_extra_s: float  # extra delay before relaxing after a relax cue
    repetition_log_sd: float  # pattern variability between repetitions of a gesture
    overshoot: float  # onset overshoot of the effort (fraction of the hold level)
    overshoot_tau_s: float  # its decay time constant
    onset_pattern_log_sd: float  # per-electrode pattern difference of the onset burst
    release_burst: float  # antagonist effort burst on relaxing (fraction of full effort)
    release_burst_tau_s: float
    fatigue_tau_s: float
    recovery_tau_s: float
    fatigue_depth: float


# ------------------------------------------------------------------------- patterns


def angular_pattern(centre: float, kappa: float, base: float) -> np.ndarray:
    """Smooth ring profile (8,) peaking at 1 on electrode position `centre` (fractional)."""
    theta = 2.0 * np.pi / N_CHANNELS * (np.arange(N_CHANNELS) - centre)
    return base + (1.0 - base) * np.exp(kappa * (np.cos(theta) - 1.0))


def rotate_pattern(pattern: ArrayLike, rotation: float) -> np.ndarray:
    """Circular linear interpolation: ``out[c] = pattern[c - rotation]``.

    A rotation of +1 moves what electrode 0 saw to electrode 1 (``np.roll(p, 1)``); a
    fractional rotation blends the two neighbours, as an electrode between two muscle
    bellies sees part of each. Integer rotations are exact permutations.
    """
    p = np.asarray(pattern, dtype=float)
    pos = (np.arange(N_CHANNELS) - float(rotation)) % N_CHANNELS
    i0 = np.floor(pos).astype(int) % N_CHANNELS
    f = pos - np.floor(pos)
    return (1.0 - f) * p[i0] + f * p[(i0 + 1) % N_CHANNELS]


def circulant_sqrt(corr_by_distance: Sequence[float]) -> np.ndarray:
    """Symmetric square root of the circulant correlation matrix (clipped to PSD)."""
    row = np.array([corr_by_distance[min(d, N_CHANNELS - d)] for d in range(N_CHANNELS)])
    idx = (np.arange(N_CHANNELS)[None, :] - np.arange(N_CHANNELS)[:, None]) % N_CHANNELS
    r = row[idx]
    vals, vecs = np.linalg.eigh(r)
    vals = np.clip(vals, 1e-3, None)
    s = (vecs * np.sqrt(vals)) @ vecs.T
    s /= np.sqrt((s**2).sum(axis=0))[None, :]  # unit variance per channel
    return s


def unit_taps(taps: Sequence[float]) -> np.ndarray:
    """FIR taps scaled to unit output variance for unit white input."""
    h = np.asarray(taps, dtype=float)
    return h / float(np.sqrt(np.sum(h * h)))


# ------------------------------------------------------------------------- subjects


def _tup(a: np.ndarray) -> Pattern:
    return tuple(round(float(v), 6) for v in a)


def make_subject(
    id: str,
    age: int,
    mas_extensor: tuple[int, int, int],
    mas_flexor: tuple[int, int, int],
    seed: int,
    reaction_median_s: float = REACTION_MEDIAN_S,
) -> SubjectParams:
    """Derive a subject from clinical scores and a seed (population draws + MAS rules)."""
    for s in (*mas_extensor, *mas_flexor):
        if not 0 <= s <= MAS_MAX:
            raise ValueError(f"MAS score {s} outside 0..4")
    rng = np.random.default_rng(np.random.SeedSequence([0x5B1EC7, int(seed)]))
    ext_idx = float(np.mean(mas_extensor)) / MAS_MAX
    flex_idx = float(np.mean(mas_flexor)) / MAS_MAX
    finger_flex = mas_flexor[2] / MAS_MAX
    elbow_flex = mas_flexor[0] / MAS_MAX

    ext_centre = rng.uniform(*EXT_CENTRE_RANGE)
    flex_centre = ext_centre + FLEX_OFFSET + FLEX_OFFSET_SD * rng.standard_normal()
    ext = angular_pattern(ext_centre, EXT_KAPPA, EXT_BASE)
    ext *= np.exp(PATTERN_LOG_SD * rng.standard_normal(N_CHANNELS))
    flex = angular_pattern(flex_centre, FLEX_KAPPA, FLEX_BASE)
    flex *= np.exp(PATTERN_LOG_SD * rng.standard_normal(N_CHANNELS))
    prox = angular_pattern(flex_centre + N_CHANNELS / 2, PROX_KAPPA, PROX_BASE)
    prox *= np.exp(PATTERN_LOG_SD * rng.standard_normal(N_CHANNELS))
    shift = rng.uniform(*TENDON_SHIFT_RANGE) * rng.choice([-1.0, 1.0])
    ext_ret = rotate_pattern(ext, shift)
    ext_ret *= np.exp(TENDON_PATTERN_LOG_SD * rng.standard_normal(N_CHANNELS))

    rest_rms = REST_RMS_MEDIAN * np.exp(REST_RMS_LOG_SD * rng.standard_normal(N_CHANNELS))
    floor = np.sqrt(np.clip(rest_rms**2 - WHITE_RMS**2 - 1.0 / 12.0, 0.0, None))
    open_gain = OPEN_GAIN_MEDIAN * float(np.exp(OPEN_GAIN_LOG_SD * rng.standard_normal()))
    close_gain = CLOSE_GAIN_MEDIAN * float(np.exp(CLOSE_GAIN_LOG_SD * rng.standard_normal()))
    h = np.asarray(CARRIER_TAPS[1:]) + np.asarray(CARRIER_TAPS_SD) * rng.standard_normal(2)
    corr_scale = float(np.exp(CARRIER_CORR_LOG_SD * rng.standard_normal()))
    corr = np.clip(np.asarray(CARRIER_CORR_BY_DISTANCE[1:]) * corr_scale, -0.2, 0.9)

    return SubjectParams(
        id=id,
        age=int(age),
        mas_extensor=tuple(int(v) for v in mas_extensor),  # type: ignore[arg-type]
        mas_flexor=tuple(int(v) for v in mas_flexor),  # type: ignore[arg-type]
        seed=int(seed),
        spasticity=(sum(mas_extensor) + sum(mas_flexor)) / (6 * MAS_MAX),
        flexor_spasticity=flex_idx,
        extensor_spasticity=ext_idx,
        ext_pattern=_tup(ext),
        ext_pattern_retracted=_tup(ext_ret),
        flex_pattern=_tup(flex),
        prox_pattern=_tup(prox),
        floor_rms=_tup(floor),
        carrier_taps=(1.0, round(float(h[0]), 6), round(float(h[1]), 6)),
        carrier_corr=(1.0, *_tup(corr)),
        open_gain=round(open_gain, 4),
        close_gain=round(close_gain, 4),
        coactivation=COACT_GAIN * flex_idx,
        tone_flexor=TONE_FLEXOR * flex_idx,
        tone_extensor=TONE_EXTENSOR * ext_idx,
        reflex_position=REFLEX_POSITION * finger_flex,
        reflex_velocity=REFLEX_VELOCITY * finger_flex,
        lift_gain=LIFT_GAIN,
        lift_synergy=LIFT_SYNERGY * elbow_flex,
        reaction_median_s=float(reaction_median_s),
        reaction_log_sd=REACTION_LOG_SD,
        release_extra_s=RELEASE_EXTRA_S,
        repetition_log_sd=REPETITION_LOG_SD,
        overshoot=OVERSHOOT,
        overshoot_tau_s=OVERSHOOT_TAU_S,
        onset_pattern_log_sd=ONSET_PATTERN_LOG_SD,
        release_burst=RELEASE_BURST,
        release_burst_tau_s=RELEASE_BURST_TAU_S,
        fatigue_tau_s=FATIGUE_TAU_S / (1.0 + 2.0 * flex_idx),
        recovery_tau_s=RECOVERY_TAU_S,
        fatigue_depth=FATIGUE_DEPTH,
    )


def subjects() -> dict[str, SubjectParams]:
    """Subjects A to D: age and MAS from the paper's demographic table, fixed seeds."""
    return {
        sid: make_subject(sid, age, ext, flex, SUBJECT_SEEDS[sid])
        for sid, (age, ext, flex) in PAPER_TABLE.items()
    }


def healthy(seed: int, id: str | None = None) -> SubjectParams:
    """A reference subject with all MAS scores 0 and the healthy reaction delay: what the
    calibration compares with the real (healthy) recordings."""
    return make_subject(
        id or f"H{seed}",
        30,
        (0, 0, 0),
        (0, 0, 0),
        1000 + int(seed),
        reaction_median_s=HEALTHY_REACTION_MEDIAN_S,
    )


# ------------------------------------------------------------------------ generator


def _per_sample(
    values: ArrayLike | None, n: int, name: str, repeat: int, lo: float, hi: float
) -> np.ndarray:
    if values is None:
        return np.zeros(n * repeat)
    a = np.asarray(values, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have one value per timeline sample ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)) or a.min(initial=lo) < lo or a.max(initial=hi) > hi:
        raise ValueError(f"{name} must lie in {lo}..{hi}")
    return np.repeat(a, repeat)


class SubjectStream:
    """Stateful generator: feed the timeline chunk by chunk (closed loop with the plant).

    Chunks give the same output as one call over the whole timeline (same seed): all
    filters carry their state and the per-sample random draws are taken in order from one
    stream, the per-cue reaction delays from another.
    """

    def __init__(
        self, subject: SubjectParams, *, mode: int, seed: int, rotation: float = 0.0
    ) -> None:
        if mode not in (EMG_MODE_RAW, EMG_MODE_ENVELOPE):
            raise ValueError(f"unknown EMG mode {mode:#x}")
        self.subject = subject
        self.mode = mode
        self.rotation = float(rotation)
        noise_seq, cue_seq = np.random.SeedSequence([0xE3C, int(seed)]).spawn(2)
        self._rng = np.random.default_rng(noise_seq)
        self._cue_rng = np.random.default_rng(cue_seq)
        s = subject
        self._ext = rotate_pattern(s.ext_pattern, rotation)
        self._ext_ret = rotate_pattern(s.ext_pattern_retracted, rotation)
        self._flex = rotate_pattern(s.flex_pattern, rotation)
        self._prox = rotate_pattern(s.prox_pattern, rotation)
        self._floor = np.asarray(s.floor_rms, dtype=float)
        self._taps = unit_taps(s.carrier_taps)
        self._mix = circulant_sqrt(s.carrier_corr)
        # state
        self._t = 0  # raw samples generated so far (pre-roll excluded)
        self._cue: int | None = None  # last instructed intent
        self._act: int = RELAX  # realised intent
        # (raw sample index, intent, repetition pattern factors, onset-burst factors)
        self._pending: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self._rep_ext = np.ones(N_CHANNELS)
        self._rep_flex = np.ones(N_CHANNELS)
        self._burst_ext = np.ones(N_CHANNELS)
        self._burst_flex = np.ones(N_CHANNELS)
        self._last_switch = 0
        self._e_open = 0.0
        self._e_close = 0.0
        self._burst_open = 0.0  # remaining onset overshoot of the current repetition
        self._burst_close = 0.0
        self._release_open = 0.0  # remaining antagonist burst after letting go
        self._release_close = 0.0
        self._prev_act = RELAX
        self._fatigue = 0.0
        self._jit = self._rng.standard_normal(5)  # AR(1) states: ext, flex, tone, prox, rest
        self._w_hist = self._rng.standard_normal((len(self._taps) - 1, N_CHANNELS))
        self._tendon_prev: float | None = None
        self._env_hist: np.ndarray | None = None  # last ENVELOPE_WINDOW |x - DC| rows

    # -- public -------------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        return RAW_RATE_HZ if self.mode == EMG_MODE_RAW else ENVELOPE_RATE_HZ

    @property
    def fatigue(self) -> float:
        """Current fatigue state F (0 fresh .. 1)."""
        return self._fatigue

    def generate(
        self,
        timeline: ArrayLike,
        tendon_state: ArrayLike | None = None,
        arm_lifted: ArrayLike | None = None,
    ) -> np.ndarray:
        """Next chunk of output, one row per timeline entry (at :attr:`rate_hz`).

        `timeline` holds instructed intents (RELAX/OPEN/CLOSE); `tendon_state` the tendon
        retraction 0 (extended, hand closed) .. 1 (retracted, hand open); `arm_lifted`
        0 (forearm on the table) .. 1 (lifted). Both default to 0.
        """
        cue = np.asarray(timeline)
        if cue.ndim != 1:
            raise ValueError(f"timeline must be 1-D, got shape {cue.shape}")
        n = cue.shape[0]
        if n and not np.isin(cue, (RELAX, OPEN, CLOSE)).all():
            raise ValueError("timeline values must be RELAX (0), OPEN (1) or CLOSE (2)")
        rep = 1 if self.mode == EMG_MODE_RAW else DECIMATION
        cue_raw = np.repeat(cue.astype(int), rep)
        tendon = _per_sample(tendon_state, n, "tendon_state", rep, 0.0, 1.0)
        lifted = _per_sample(arm_lifted, n, "arm_lifted", rep, 0.0, 1.0)
        if self.mode == EMG_MODE_RAW:
            x = self._raw(cue_raw, tendon, lifted)
            q = np.clip(np.round(x), INT8_MIN, INT8_MAX).astype(np.int32)
            return q.reshape(n, N_CHANNELS)
        if n == 0:
            return np.zeros((0, N_CHANNELS), dtype=np.uint16)
        if self._env_hist is None:  # the armband was already streaming: pre-roll
            pre = self._raw(
                np.full(ENVELOPE_WINDOW, cue_raw[0]),
                np.full(ENVELOPE_WINDOW, tendon[0]),
                np.full(ENVELOPE_WINDOW, lifted[0]),
                preroll=True,
            )
            self._env_hist = np.abs(pre - DC_OFFSET)
        x = self._raw(cue_raw, tendon, lifted)
        rect = np.vstack([self._env_hist, np.abs(x - DC_OFFSET)])
        self._env_hist = rect[-ENVELOPE_WINDOW:]
        csum = np.vstack([np.zeros((1, N_CHANNELS)), np.cumsum(rect, axis=0)])
        ends = ENVELOPE_WINDOW + DECIMATION * np.arange(n) + DECIMATION  # exclusive
        env = ENVELOPE_GAIN * (csum[ends] - csum[ends - ENVELOPE_WINDOW])
        return np.clip(np.round(env), 0, UINT16_MAX).astype(np.uint16)

    # -- internals ----------------------------------------------------------------------

    def _realise(self, cue: np.ndarray, preroll: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        """Realised intent per raw sample (each cue change takes effect after a reaction
        delay) and per-sample (n, 8) pattern factors: repetition and onset-burst factors of
        the extensor and flexor groups (fresh draws each time an open or a close starts,
        kept while it decays)."""
        n = cue.shape[0]
        s = self.subject
        if self._cue is None:  # the subject is already in the first instructed state
            self._cue = int(cue[0]) if n else RELAX
            self._act = self._cue
            self._e_open = 1.0 if self._act == OPEN else 0.0
            self._e_close = 1.0 if self._act == CLOSE else 0.0
            self._prev_act = self._act
        fac = [np.empty((n, N_CHANNELS)) for _ in range(4)]  # rep ext/flex, burst ext/flex
        if preroll:
            for f, v in zip(fac, self._factors(), strict=True):
                f[:] = v
            return np.full(n, self._act), fac
        t0 = self._t
        changes = np.flatnonzero(np.diff(np.r_[self._cue, cue]) != 0)
        for k in changes:
            z = self._cue_rng.standard_normal(1 + N_CHANNELS)
            delay = s.reaction_median_s * np.exp(s.reaction_log_sd * float(z[0]))
            if int(cue[k]) == RELAX:
                delay += s.release_extra_s
            at = max(t0 + int(k) + int(round(delay * RAW_RATE_HZ)), self._last_switch)
            self._last_switch = at
            zb = self._cue_rng.standard_normal(N_CHANNELS)
            sd_r, sd_b = s.repetition_log_sd, s.onset_pattern_log_sd
            vec = np.exp(sd_r * z[1:] - sd_r**2)
            burst = np.exp(sd_b * zb - sd_b**2)
            self._pending.append((at, int(cue[k]), vec, burst))
        if n:
            self._cue = int(cue[-1])
        act = np.empty(n, dtype=int)
        pos = 0
        while pos < n:
            if self._pending and self._pending[0][0] <= t0 + pos:
                _, self._act, vec, burst = self._pending.pop(0)
                if self._act == OPEN:
                    self._rep_ext, self._burst_ext = vec, burst
                elif self._act == CLOSE:
                    self._rep_flex, self._burst_flex = vec, burst
                continue
            stop = n if not self._pending else min(n, self._pending[0][0] - t0)
            act[pos:stop] = self._act
            for f, v in zip(fac, self._factors(), strict=True):
                f[pos:stop] = v
            pos = stop
        return act, fac

    def _factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self._rep_ext, self._rep_flex, self._burst_ext, self._burst_flex

    def _raw(
        self, cue: np.ndarray, tendon: np.ndarray, lifted: np.ndarray, preroll: bool = False
    ) -> np.ndarray:
        """Continuous (unquantised, unclipped) raw signal for `cue` (one row per sample)."""
        s = self.subject
        n = cue.shape[0]
        act, (rep_ext, rep_flex, burst_ext, burst_flex) = self._realise(cue, preroll)
        dt = 1.0 / RAW_RATE_HZ
        a_up = 1.0 - np.exp(-dt / ACTIVATION_TAU_UP_S)
        a_dn = 1.0 - np.exp(-dt / ACTIVATION_TAU_DOWN_S)
        e_open = np.empty(n)
        e_close = np.empty(n)
        beta_o = np.empty(n)  # share of the target that is onset overshoot
        beta_c = np.empty(n)
        fat = np.empty(n)
        eo, ec, f = self._e_open, self._e_close, self._fatigue
        bo, bc, pa = self._burst_open, self._burst_close, self._prev_act
        kf = dt / s.fatigue_tau_s
        kr = dt / s.recovery_tau_s
        dec = float(np.exp(-dt / s.overshoot_tau_s))
        ro, rc = self._release_open, self._release_close
        dec_r = float(np.exp(-dt / s.release_burst_tau_s))
        for i, a in enumerate(act.tolist()):
            if a != pa:
                if a == OPEN:  # a new repetition starts with the dynamic overshoot
                    bo = s.overshoot
                elif a == CLOSE:
                    bc = s.overshoot
                elif pa == CLOSE:  # letting go of a grip: antagonist (extensor) burst
                    ro = s.release_burst
                elif pa == OPEN:
                    rc = s.release_burst
                pa = a
            to = 1.0 + bo if a == OPEN else ro
            tc = 1.0 + bc if a == CLOSE else rc
            bo *= dec
            bc *= dec
            ro *= dec_r
            rc *= dec_r
            eo += (to - eo) * (a_up if to > eo else a_dn)
            ec += (tc - ec) * (a_up if tc > ec else a_dn)
            f += kf * min(eo, 1.0) * (1.0 - f) - kr * (1.0 - min(eo, 1.0)) * f
            e_open[i] = eo
            e_close[i] = ec
            beta_o[i] = bo / (1.0 + bo)
            beta_c[i] = bc / (1.0 + bc)
            fat[i] = f
        self._e_open, self._e_close, self._fatigue = eo, ec, f
        self._burst_open, self._burst_close, self._prev_act = bo, bc, pa
        self._release_open, self._release_close = ro, rc

        draws = self._rng.standard_normal((n, 3 * N_CHANNELS + 5))
        w = draws[:, :N_CHANNELS]
        fast = draws[:, N_CHANNELS : 2 * N_CHANNELS]
        white = draws[:, 2 * N_CHANNELS : 3 * N_CHANNELS]
        innov = draws[:, 3 * N_CHANNELS :]

        # slow jitter per muscle group and of the rest floor: unit AR(1) u, j = exp(sd u -
        # sd^2) so that E[j^2] = 1
        logj = np.empty((n, 5))
        for a, b, tau, sd in (
            (0, 4, JITTER_TAU_S, JITTER_LOG_SD),
            (4, 5, REST_JITTER_TAU_S, REST_JITTER_LOG_SD),
        ):
            phi = float(np.exp(-dt / tau))
            u, _ = lfilter(
                [np.sqrt(1.0 - phi * phi)],
                [1.0, -phi],
                innov[:, a:b],
                axis=0,
                zi=(phi * self._jit[a:b])[None, :],
            )
            if n:
                self._jit[a:b] = u[-1]
            logj[:, a:b] = sd * u - sd * sd
        jit = np.exp(logj)
        j_ext, j_flex, j_tone, j_prox, j_rest = (jit[:, i] for i in range(5))

        prev = tendon[0] if self._tendon_prev is None else self._tendon_prev
        vel = np.diff(np.r_[prev, tendon]) * RAW_RATE_HZ
        if n:
            self._tendon_prev = float(tendon[-1])
        stretch = np.clip(vel, 0.0, None)

        fatigue_scale = 1.0 - s.fatigue_depth * fat
        a_ext = s.open_gain * (e_open * fatigue_scale * j_ext + s.tone_extensor * j_tone)
        a_flex = s.close_gain * (
            e_close * j_flex
            + s.coactivation * e_open * fatigue_scale * j_flex
            + (s.tone_flexor + s.reflex_position * tendon + s.reflex_velocity * stretch) * j_tone
            + s.lift_synergy * lifted * j_prox
        )
        a_prox = s.close_gain * s.lift_gain * lifted * j_prox
        # the onset burst has its own pattern, blending into the hold's as it decays
        rep_ext = rep_ext * (1.0 + beta_o[:, None] * (burst_ext - 1.0))
        rep_flex = rep_flex * (1.0 + beta_c[:, None] * (burst_flex - 1.0))
        p_ext = ((1.0 - tendon)[:, None] * self._ext + tendon[:, None] * self._ext_ret) * rep_ext
        amp2 = (
            (j_rest[:, None] * self._floor) ** 2
            + (a_ext[:, None] * p_ext) ** 2
            + (a_flex[:, None] * self._flex * rep_flex) ** 2
            + (a_prox[:, None] * self._prox) ** 2
        )

        # carrier: 3-tap FIR over time, circulant mixing across channels
        wh = np.vstack([self._w_hist, w])
        k = len(self._taps)
        self._w_hist = wh[len(wh) - (k - 1) :]
        z = sum(self._taps[j] * wh[k - 1 - j : k - 1 - j + n] for j in range(k))
        z = np.asarray(z) @ self._mix
        m = np.exp(FAST_LOG_SD * fast - FAST_LOG_SD**2)
        x = np.sqrt(amp2) * m * z + WHITE_RMS * white + DC_OFFSET
        if not preroll:
            self._t += n
        return x


def generate(
    subject: SubjectParams,
    timeline: ArrayLike,
    *,
    mode: int,
    seed: int,
    tendon_state: ArrayLike | None = None,
    arm_lifted: ArrayLike | None = None,
    rotation: float = 0.0,
) -> np.ndarray:
    """Myo EMG for a per-sample intent `timeline` at the mode's rate.

    Args:
        subject: from :func:`subjects`, :func:`healthy` or :func:`make_subject`.
        timeline: instructed intent per output sample (RELAX=0, OPEN=1, CLOSE=2), at
            200 Hz for mode 0x03 and 50 Hz for mode 0x01.
        mode: :data:`host.datasets.EMG_MODE_RAW` (0x03) or ``EMG_MODE_ENVELOPE`` (0x01).
        seed: noise and reaction-delay seed (same seed, same output).
        tendon_state: per-sample tendon retraction 0 (extended) .. 1 (retracted).
        arm_lifted: per-sample 0 (forearm on the table) .. 1 (lifted, pick and place).
        rotation: armband re-donning rotation in electrodes (fractional allowed).

    Returns:
        ``(n, 8)`` int32 in -128..127 (mode 0x03) or uint16 (mode 0x01).
    """
    stream = SubjectStream(subject, mode=mode, seed=seed, rotation=rotation)
    return stream.generate(timeline, tendon_state, arm_lifted)
