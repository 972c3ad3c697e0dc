"""Statistics that compare emulated subjects with real Myo recordings, and the one-off fit
of the generator's population constants (:mod:`hil.subjects`).

    python -m hil.calibration          # re-measure the constants, compare, print

A *session* is one donning: ``{0: rest, 2: wrist extension (open), 7: fist (close)}``, each
an ``(emg, intent)`` pair of raw 200 Hz int8-range samples and per-sample intent, exactly
the layout of the myo-readings dataset (60 s per file; gesture files alternate 5 s rest /
5 s gesture). :func:`synthetic_session` renders the same protocol with the generator, so
both sides go through the same statistics:

* per-channel RMS at rest (rest file) and in steady gestures (quantiles over channels and
  sessions), and the gesture-to-rest RMS ratio;
* lag-1 and lag-2 autocorrelation and kurtosis of the raw signal in steady gestures;
* the 8x8 channel correlation of the raw signal and of the firmware's envelopes
  (``core.features.raw_to_frames``: sum of |x| over 40 samples every 4th sample);
* the clipping rate of each gesture file;
* quantiles of the firmware envelope features at rest and in steady gestures;
* the onset delay after a rest-to-gesture label change.

The real participants had no stroke: these statistics calibrate the noise, spectrum,
correlation and amplitude distributions, not the stroke-specific effects.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from hil import subjects as S
from host.datasets import CLOSE, EMG_MODE_RAW, OPEN, RELAX, load_myo_readings_session
from host.firmware import use_firmware

use_firmware()
from core import features  # noqa: E402  (the firmware's own envelope)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"
REST_FILE, OPEN_FILE, CLOSE_FILE = 0, 2, 7
GESTURE_OF_FILE = {OPEN_FILE: OPEN, CLOSE_FILE: CLOSE}
STEADY_SKIP_START = 200  # samples (1 s) after a label change
STEADY_SKIP_END = 50  # samples (0.25 s) before the next change
FILE_SAMPLES = 12000  # 60 s at 200 Hz
HOLD_SAMPLES = 1000  # 5 s
QUANTILES = (0.1, 0.5, 0.9)
CLIP_LO, CLIP_HI = -128, 127

Session = dict[int, tuple[np.ndarray, np.ndarray]]


# --------------------------------------------------------------------------- sessions


def real_sessions(data: Path = DATA) -> dict[str, Session]:
    """Every ``<participant>-<session>`` folder under `data`, loaded."""
    out: dict[str, Session] = {}
    for folder in sorted(p for p in data.iterdir() if p.is_dir()):
        recs = load_myo_readings_session(folder)
        out[folder.name] = {
            g: (r.emg.astype(np.int32), r.intent.astype(int)) for g, r in recs.items()
        }
    return out


def participant(name: str) -> str:
    return name.split("-")[0]


def protocol_timeline(gesture: int | None, n: int = FILE_SAMPLES) -> np.ndarray:
    """The dataset's timeline: all rest, or 5 s rest / 5 s `gesture` alternating."""
    t = np.full(n, RELAX, dtype=int)
    if gesture is not None:
        on = (np.arange(n) // HOLD_SAMPLES) % 2 == 1
        t[on] = gesture
    return t


def synthetic_session(subject: S.SubjectParams, seed: int, rotation: float = 0.0) -> Session:
    """The myo-readings protocol rendered by the generator (raw mode, 200 Hz)."""
    out: Session = {}
    for k, (f, g) in enumerate(((REST_FILE, None), (OPEN_FILE, OPEN), (CLOSE_FILE, CLOSE))):
        tl = protocol_timeline(g)
        emg = S.generate(subject, tl, mode=EMG_MODE_RAW, seed=seed * 10 + k, rotation=rotation)
        out[f] = (emg, tl)
    return out


def synthetic_population(
    n_participants: int = 4, n_donnings: int = 3, seed: int = 0, **overrides: float
) -> dict[str, Session]:
    """Healthy reference subjects, each donned `n_donnings` times (calibrated rotation sd);
    `overrides` replace SubjectParams fields (the calibration switches effects off)."""
    rng = np.random.default_rng(seed)
    out: dict[str, Session] = {}
    for p in range(n_participants):
        subj = replace(S.healthy(p), **overrides)  # type: ignore[arg-type]
        for d in range(n_donnings):
            rot = float(rng.normal(0.0, S.DONNING_ROTATION_SD)) if d else 0.0
            out[f"{subj.id}-{d + 1}"] = synthetic_session(subj, seed=100 * p + d, rotation=rot)
    return out


# ------------------------------------------------------------------------- statistics


def segments(intent: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of constant intent: (start, stop, value)."""
    intent = np.asarray(intent)
    if intent.size == 0:
        return []
    cut = np.flatnonzero(np.diff(intent)) + 1
    b = np.r_[0, cut, intent.size]
    return [(int(b[i]), int(b[i + 1]), int(intent[b[i]])) for i in range(len(b) - 1)]


def steady_runs(intent: np.ndarray, value: int | None = None) -> list[tuple[int, int]]:
    """Inner parts of gesture runs (all non-rest, or `value`), skipping the transitions."""
    out = []
    for a, b, v in segments(intent):
        if v == RELAX or (value is not None and v != value):
            continue
        a2, b2 = a + STEADY_SKIP_START, b - STEADY_SKIP_END
        if b2 - a2 > 50:
            out.append((a2, b2))
    return out


def _take(emg: np.ndarray, runs: Sequence[tuple[int, int]]) -> np.ndarray:
    if not runs:
        return np.zeros((0, emg.shape[1]))
    return np.vstack([emg[a:b] for a, b in runs]).astype(float)


def channel_rms(x: np.ndarray) -> np.ndarray:
    """Per-channel RMS about the mean (the DC offset is not activity)."""
    x = np.asarray(x, dtype=float)
    return np.sqrt(np.mean((x - x.mean(axis=0)) ** 2, axis=0))


def autocorr(
    emg: np.ndarray, runs: Sequence[tuple[int, int]], lags: Sequence[int] = (1, 2)
) -> np.ndarray:
    """Mean over channels of the lag-k autocorrelation, pooled inside runs (no joins)."""
    num = np.zeros((len(lags), emg.shape[1]))
    den = np.zeros(emg.shape[1])
    for a, b in runs:
        x = emg[a:b].astype(float)
        x = x - x.mean(axis=0)
        den += np.sum(x * x, axis=0)
        for i, k in enumerate(lags):
            num[i] += np.sum(x[:-k] * x[k:], axis=0)
    return (num / den).mean(axis=1)


def kurtosis(
    emg: np.ndarray, runs: Sequence[tuple[int, int]], lo: float = 10.0, hi: float = 40.0
) -> float:
    """Median kurtosis over (run, channel) pairs whose RMS is in lo..hi counts (above the
    floor, rarely clipped); per run, so amplitude changes between holds do not count."""
    ks = []
    for a, b in runs:
        x = emg[a:b].astype(float)
        x = x - x.mean(axis=0)
        r = np.sqrt(np.mean(x**2, axis=0))
        k = np.mean(x**4, axis=0) / np.maximum(r, 1e-9) ** 4
        ks.extend(k[(r >= lo) & (r <= hi)].tolist())
    return float(np.median(ks)) if ks else float("nan")


def corr_matrix(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    c = np.corrcoef(x.T)
    return np.nan_to_num(c, nan=0.0)


def corr_by_distance(c: np.ndarray) -> np.ndarray:
    """Mean correlation between electrodes 0..4 apart around the ring."""
    n = c.shape[0]
    out = np.zeros(n // 2 + 1)
    for d in range(n // 2 + 1):
        out[d] = np.mean([c[i, (i + d) % n] for i in range(n)])
    return out


def envelope_frames(emg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The firmware's raw-mode features (frames (m, 8), last raw index (m,))."""
    frames, last = features.raw_to_frames(np.asarray(emg, dtype=int).tolist())
    return np.asarray(frames, dtype=float).reshape(-1, S.N_CHANNELS), np.asarray(last)


def clip_rate(emg: np.ndarray) -> float:
    e = np.asarray(emg)
    return float(np.mean((e <= CLIP_LO) | (e >= CLIP_HI)))


def transition_delays(
    emg: np.ndarray,
    intent: np.ndarray,
    release: bool = False,
    frames: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Seconds from each rest-to-gesture label change (or gesture-to-rest, `release`)
    until the summed firmware envelope first crosses halfway between the rest level and
    the hold level. `frames`: the file's :func:`envelope_frames`, if already computed."""
    env, last = frames if frames is not None else envelope_frames(emg)
    tot = env.sum(axis=1)
    out = []
    for a, b, v in segments(intent):
        if v == RELAX or a < 600 or b - a < 800 or (release and b + 400 > len(intent)):
            continue
        rest = np.median(tot[(last >= a - 100) & (last < a)])
        hold = np.median(tot[(last >= a + 300) & (last < b - 50)])
        if hold <= rest:
            continue
        half = (rest + hold) / 2
        if release:
            hit = np.flatnonzero((last >= b) & (tot < half))
            t0 = b
        else:
            hit = np.flatnonzero((last >= a - 100) & (tot > half))
            t0 = a
        if hit.size:
            out.append((last[hit[0]] - t0) / S.RAW_RATE_HZ)
    return np.asarray(out)


PROFILE_T_S = np.arange(0.5, 4.76, 0.25)  # seconds after the onset label change


def onset_profile(sessions: dict[str, Session]) -> np.ndarray:
    """Median over holds of the summed envelope at PROFILE_T_S after each rest-to-gesture
    label change, as (x - rest) / (late hold - rest); late hold = 3 s .. 4.75 s."""
    prof = []
    for sess in sessions.values():
        for f in (OPEN_FILE, CLOSE_FILE):
            emg, intent = sess[f]
            frames, last = envelope_frames(emg)
            tot = frames.sum(axis=1)
            for a, b, v in segments(intent):
                if v == RELAX or a < 600 or b - a < 990:
                    continue
                rest = np.median(tot[(last >= a - 500) & (last < a)])
                late = np.median(tot[(last >= a + 600) & (last < a + 950)])
                if late <= rest:
                    continue
                idx = np.searchsorted(last, a + np.round(PROFILE_T_S * S.RAW_RATE_HZ))
                prof.append((tot[np.minimum(idx, len(tot) - 1)] - rest) / (late - rest))
    return np.median(np.array(prof), axis=0)


@dataclass(frozen=True)
class SessionStats:
    name: str
    rest_rms: np.ndarray  # (8,) rest file
    open_rms: np.ndarray  # (8,) steady wrist extension
    close_rms: np.ndarray  # (8,) steady fist
    acf_gesture: np.ndarray  # (2,) lag 1, 2 in steady gestures
    acf_rest: np.ndarray  # (2,) rest file
    kurtosis: float  # steady gestures
    raw_corr: np.ndarray  # (8, 8) gesture files, whole
    env_corr: np.ndarray  # (8, 8) firmware envelopes of the gesture files
    clip_open: float
    clip_close: float
    env_rest: np.ndarray  # quantiles of rest-file envelope values
    env_gesture: np.ndarray  # quantiles of steady-gesture envelope values
    onset_s: float  # median onset delay
    release_s: float  # median release delay

    @property
    def ratio(self) -> float:
        """Gesture-to-rest RMS ratio: median over channels of max(open, close) / rest."""
        return float(np.median(np.maximum(self.open_rms, self.close_rms) / self.rest_rms))


def session_stats(name: str, sess: Session) -> SessionStats:
    rest_emg, _ = sess[REST_FILE]
    o_emg, o_int = sess[OPEN_FILE]
    c_emg, c_int = sess[CLOSE_FILE]
    o_runs, c_runs = steady_runs(o_int), steady_runs(c_int)
    acf_g = (autocorr(o_emg, o_runs) + autocorr(c_emg, c_runs)) / 2
    acf_r = autocorr(rest_emg, [(0, len(rest_emg))])
    raw_corr = corr_matrix(np.vstack([o_emg, c_emg]))
    fo, lo_ = envelope_frames(o_emg)
    fc, lc = envelope_frames(c_emg)
    fr, _ = envelope_frames(rest_emg)
    env_corr = corr_matrix(np.vstack([fo, fc]))

    def steady_frames(
        frames: np.ndarray, last: np.ndarray, runs: list[tuple[int, int]]
    ) -> np.ndarray:
        m = np.zeros(len(last), dtype=bool)
        for a, b in runs:
            m |= (last >= a + S.ENVELOPE_WINDOW) & (last < b)
        return frames[m]

    env_g = np.vstack([steady_frames(fo, lo_, o_runs), steady_frames(fc, lc, c_runs)])
    onsets = np.r_[
        transition_delays(o_emg, o_int, frames=(fo, lo_)),
        transition_delays(c_emg, c_int, frames=(fc, lc)),
    ]
    releases = np.r_[
        transition_delays(o_emg, o_int, True, frames=(fo, lo_)),
        transition_delays(c_emg, c_int, True, frames=(fc, lc)),
    ]
    return SessionStats(
        name=name,
        rest_rms=channel_rms(rest_emg),
        open_rms=channel_rms(_take(o_emg, o_runs)),
        close_rms=channel_rms(_take(c_emg, c_runs)),
        acf_gesture=acf_g,
        acf_rest=acf_r,
        kurtosis=kurtosis(
            np.vstack([o_emg, c_emg]),
            o_runs + [(a + len(o_emg), b + len(o_emg)) for a, b in c_runs],
        ),
        raw_corr=raw_corr,
        env_corr=env_corr,
        clip_open=clip_rate(o_emg),
        clip_close=clip_rate(c_emg),
        env_rest=np.quantile(fr, QUANTILES),
        env_gesture=np.quantile(env_g, QUANTILES),
        onset_s=float(np.median(onsets)) if onsets.size else float("nan"),
        release_s=float(np.median(releases)) if releases.size else float("nan"),
    )


def all_stats(sessions: dict[str, Session]) -> list[SessionStats]:
    return [session_stats(k, v) for k, v in sessions.items()]


def pooled_rms_quantiles(stats: Iterable[SessionStats], field: str) -> np.ndarray:
    vals = np.concatenate([getattr(s, field) for s in stats])
    return np.quantile(vals, QUANTILES)


def by_participant(stats: Sequence[SessionStats]) -> dict[str, list[SessionStats]]:
    out: dict[str, list[SessionStats]] = {}
    for s in stats:
        out.setdefault(participant(s.name), []).append(s)
    return out


def participant_range(stats: Sequence[SessionStats], field: str) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over participants of the pooled per-channel RMS quantiles."""
    q = np.array([pooled_rms_quantiles(v, field) for v in by_participant(stats).values()])
    return q.min(axis=0), q.max(axis=0)


def corr_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Frobenius distance between the off-diagonal parts of two correlation matrices."""
    m = ~np.eye(a.shape[0], dtype=bool)
    return float(np.sqrt(np.sum((a[m] - b[m]) ** 2)))


def between_participant_distances(stats: Sequence[SessionStats], field: str) -> np.ndarray:
    out = []
    for i, a in enumerate(stats):
        for b in stats[i + 1 :]:
            if participant(a.name) != participant(b.name):
                out.append(corr_distance(getattr(a, field), getattr(b, field)))
    return np.asarray(out)


def cross_distances(
    gen: Sequence[SessionStats], real: Sequence[SessionStats], field: str
) -> np.ndarray:
    return np.asarray(
        [corr_distance(getattr(g, field), getattr(r, field)) for g in gen for r in real]
    )


# ------------------------------------------------------------------------------- fit


def _profile_fit(vs: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """Fit log v_r,c = log A_r + log p(c; centre_r, kappa, base) over recordings r.

    Returns kappa, base, centres (r,), log A (r,), log residuals (r, 8)."""
    r = vs.shape[0]
    lv = np.log(vs)
    # start: circular mean for the centre
    ang = 2 * np.pi * np.arange(S.N_CHANNELS) / S.N_CHANNELS
    c0 = (np.angle((vs * np.exp(1j * ang)).sum(axis=1)) / (2 * np.pi) * S.N_CHANNELS) % 8

    def resid(p: np.ndarray) -> np.ndarray:
        kappa, base = np.exp(p[0]), 1 / (1 + np.exp(-p[1]))
        cen, la = p[2 : 2 + r], p[2 + r :]
        model = np.array([np.log(S.angular_pattern(cen[i], kappa, base)) + la[i] for i in range(r)])
        return (lv - model).ravel()

    p0 = np.r_[np.log(1.5), -2.0, c0, lv.max(axis=1)]
    sol = least_squares(resid, p0)
    kappa, base = float(np.exp(sol.x[0])), float(1 / (1 + np.exp(-sol.x[1])))
    res = resid(sol.x).reshape(r, S.N_CHANNELS)
    return kappa, base, sol.x[2 : 2 + r] % S.N_CHANNELS, sol.x[2 + r :], res


def _wrap(d: np.ndarray) -> np.ndarray:
    return (d + S.N_CHANNELS / 2) % S.N_CHANNELS - S.N_CHANNELS / 2


def _ma2_taps(rho1: float, rho2: float) -> tuple[float, float, float]:
    def f(h: np.ndarray) -> np.ndarray:
        n = 1 + h[0] ** 2 + h[1] ** 2
        return np.array([(h[0] + h[0] * h[1]) / n - rho1, h[1] / n - rho2])

    sol = least_squares(f, np.array([rho1, rho2]))
    return 1.0, float(sol.x[0]), float(sol.x[1])


def _log_envelope_stats(emg: np.ndarray, runs: Sequence[tuple[int, int]]) -> tuple[float, float]:
    """Variance of the log 40-sample envelope of the 4 strongest channels in each steady
    run, and its autocorrelation at 0.5 s (25 frames); means over runs."""
    vs, acs = [], []
    for a, b in runs:
        x = np.abs(emg[a:b].astype(float) - emg[a:b].mean(axis=0))
        c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
        env = (c[S.ENVELOPE_WINDOW :] - c[: -S.ENVELOPE_WINDOW])[:: S.DECIMATION]
        top = np.argsort(-env.mean(axis=0))[:4]
        le = np.log(np.maximum(env[:, top], 1.0))
        le -= le.mean(axis=0)
        vs.append(float(np.mean(le**2)))
        acs.append(
            float(np.mean([np.corrcoef(le[:-25, j], le[25:, j])[0, 1] for j in range(le.shape[1])]))
        )
    return float(np.mean(vs)), float(np.mean(acs))


def overshoot_gain_factor(overshoot: float, tau_s: float, t0_s: float) -> float:
    """RMS factor of the onset overshoot over the steady window (1 s .. 4.75 s after the
    label change, overshoot starting t0_s after it): steady RMS / hold level."""
    t = np.arange(STEADY_SKIP_START, HOLD_SAMPLES - STEADY_SKIP_END) / S.RAW_RATE_HZ
    return float(np.sqrt(np.mean((1 + overshoot * np.exp(-(t - t0_s) / tau_s)) ** 2)))


def fit_population(
    sessions: dict[str, Session],
    simulate: bool = True,
    overshoot: tuple[float, float, float] | None = None,
) -> dict[str, float | tuple[float, ...]]:
    """Measure the generator's population constants from real sessions.

    With ``simulate=False`` the constants that need a simulation of the generator (slow and
    fast jitter, rest jitter) are skipped and the module's FAST_LOG_SD undoes the
    correlation dilution. Gains are hold levels: steady-window levels divided by
    :func:`overshoot_gain_factor` of `overshoot` = (OVERSHOOT, OVERSHOOT_TAU_S, onset s),
    the module's constants by default.
    """
    rest_all = np.vstack([s[REST_FILE][0] for s in sessions.values()]).astype(float)
    rest_rms = np.concatenate([channel_rms(s[REST_FILE][0]) for s in sessions.values()])
    p5 = float(np.quantile(rest_rms, 0.05))
    out: dict[str, float | tuple[float, ...]] = {
        "DC_OFFSET": float(rest_all.mean()),
        "WHITE_RMS": float(np.sqrt(max(p5**2 - 1 / 12, 0.0))),
        "REST_RMS_MEDIAN": float(np.median(rest_rms)),
        "REST_RMS_LOG_SD": float(np.std(np.log(rest_rms))),
    }
    acf, kurt, cbd, lvar, lac = [], [], [], [], []
    act: dict[int, list[np.ndarray]] = {OPEN_FILE: [], CLOSE_FILE: []}
    reliable: dict[int, list[np.ndarray]] = {OPEN_FILE: [], CLOSE_FILE: []}
    for sess in sessions.values():
        floor = channel_rms(sess[REST_FILE][0])
        steady = []
        for f in (OPEN_FILE, CLOSE_FILE):
            emg, intent = sess[f]
            runs = steady_runs(intent)
            acf.append(autocorr(emg, runs))
            kurt.append(kurtosis(emg, runs))
            x = _take(emg, runs)
            steady.append(x)
            g = channel_rms(x)
            a_ = np.sqrt(np.maximum(g**2 - floor**2, (0.1 * floor) ** 2))
            act[f].append(a_)
            reliable[f].append(a_ > 2 * floor)
            v, a = _log_envelope_stats(emg, runs)
            lvar.append(v)
            lac.append(a)
        xs = np.vstack(steady)
        cbd.append(corr_by_distance(corr_matrix(xs)))
    rho = np.median(np.array(acf), axis=0)
    k_real = float(np.median(kurt))

    # Slow jitter (log-envelope variance of the holds in excess of a jitter-free carrier;
    # time constant from the 0.5 s autocorrelation), fast mixture (matches the hold
    # kurtosis) and carrier (measured lag-1/2 autocorrelation and channel correlations,
    # undoing the fast mixture's dilution by exp(-s_fast^2)): iterated to a fixed point
    # against a simulation of the carrier scored by the same statistics as the data.
    v_real, a_real = float(np.mean(lvar)), float(np.mean(lac))
    c = np.median(np.array(cbd), axis=0)
    s_fast2 = float(np.log(k_real / 3.0) / 4.0) if simulate else S.FAST_LOG_SD**2
    jit_var, tau = 0.01, 0.5
    undilute = float(np.exp(s_fast2))
    taps = _ma2_taps(rho[0] * undilute, rho[1] * undilute)
    corr = tuple([1.0] + [float(v * undilute) for v in c[1:]])
    for _ in range(5 if simulate else 0):
        undilute = float(np.exp(s_fast2))
        taps = _ma2_taps(rho[0] * undilute, rho[1] * undilute)
        corr = tuple([1.0] + [float(v * undilute) for v in c[1:]])
        v0, _, _ = _simulate_holds(taps, corr, float(np.sqrt(s_fast2)), 0.0, tau)
        jit_var = max(v_real - v0, 1e-4)
        ratio = float(np.clip(a_real * v_real / jit_var, 1e-3, 0.999))
        tau = float(-0.5 / np.log(ratio))
        _, _, k_sim = _simulate_holds(
            taps, corr, float(np.sqrt(s_fast2)), float(np.sqrt(jit_var)), tau
        )
        s_fast2 = max(s_fast2 + float(np.log(k_real / k_sim)) / 4.0, 0.0)
    if simulate:
        out["JITTER_LOG_SD"] = float(np.sqrt(jit_var))
        out["JITTER_TAU_S"] = tau
        out["FAST_LOG_SD"] = float(np.sqrt(s_fast2))
    out["CARRIER_CORR_BY_DISTANCE"] = corr
    # between-session spread: taps solved per session (two gesture files each), adjacent
    # correlation per session
    undilute = float(np.exp(s_fast2))
    acf_s = np.array(acf).reshape(-1, 2, 2).mean(axis=1)
    per = np.array([_ma2_taps(r1 * undilute, r2 * undilute)[1:] for r1, r2 in acf_s])
    out["CARRIER_TAPS"] = (1.0, *(float(v) for v in np.median(per, axis=0)))
    out["CARRIER_TAPS_SD"] = tuple(float(v) for v in per.std(axis=0))
    out["CARRIER_CORR_LOG_SD"] = float(np.std(np.log(np.array(cbd)[:, 1])))
    out["_taps_of_pooled_acf"] = taps
    # rest-floor jitter
    rv, ra = zip(
        *(_rest_log_envelope_stats(sess[REST_FILE][0]) for sess in sessions.values()), strict=True
    )
    rv_real, ra_real = float(np.median(rv)), float(np.median(ra))
    r_var, r_tau = 0.0, 1.0
    for _ in range(3 if simulate else 0):
        v0, _ = _simulate_rest(0.0, r_tau)
        r_var = max(rv_real - v0, 1e-4)
        r_tau = float(-1.0 / np.log(np.clip(ra_real * rv_real / r_var, 1e-3, 0.999)))
    if simulate:
        out["REST_JITTER_LOG_SD"] = float(np.sqrt(r_var))
        out["REST_JITTER_TAU_S"] = r_tau
    out["_acf_real"] = tuple(float(v) for v in rho)
    out["_kurtosis_real"] = k_real

    # patterns and gains
    names = list(sessions)
    kx, bx, cx, lax, sdx = _profile_fit(np.array(act[OPEN_FILE]))
    kf, bf, cf, laf, sdf = _profile_fit(np.array(act[CLOSE_FILE]))
    out["EXT_KAPPA"], out["EXT_BASE"] = kx, bx
    out["FLEX_KAPPA"], out["FLEX_BASE"] = kf, bf
    # residual spread where the active amplitude is well above the floor (weak electrodes'
    # floor-subtracted estimates are noise)
    res = np.concatenate([sdx[np.array(reliable[OPEN_FILE])], sdf[np.array(reliable[CLOSE_FILE])]])
    out["PATTERN_LOG_SD"] = float(np.std(res))
    off = _wrap(cf - cx)
    out["FLEX_OFFSET"] = float(np.mean(off))
    out["FLEX_OFFSET_SD"] = float(np.std(off))
    cx_w = _wrap(cx - 1.0) + 1.0  # centres near 0..2 kept contiguous
    out["EXT_CENTRE_RANGE"] = (float(cx_w.min()), float(cx_w.max()))
    parts: dict[str, list[float]] = {}
    for nm, c_ in zip(names, cx_w, strict=True):
        parts.setdefault(participant(nm), []).append(float(c_))
    out["DONNING_ROTATION_SD"] = float(
        np.sqrt(np.mean([np.var(v, ddof=1) for v in parts.values()]))
    )
    # gains: amplitude at the peak electrode of the fitted (base..1) profile, hold level
    os_g, os_tau, os_t0 = overshoot or (S.OVERSHOOT, S.OVERSHOOT_TAU_S, S.HEALTHY_REACTION_MEDIAN_S)
    k_os = overshoot_gain_factor(os_g, os_tau, os_t0)
    out["_gain_overshoot_factor"] = k_os
    out["OPEN_GAIN_MEDIAN"] = float(np.exp(np.median(lax))) / k_os
    out["OPEN_GAIN_LOG_SD"] = float(np.std(lax))
    out["CLOSE_GAIN_MEDIAN"] = float(np.exp(np.median(laf))) / k_os
    out["CLOSE_GAIN_LOG_SD"] = float(np.std(laf))
    out["_ext_centres"] = tuple(float(v) for v in cx_w)
    out["_flex_offsets"] = tuple(float(v) for v in off)
    return out


def _simulate_holds(
    taps: Sequence[float],
    corr: Sequence[float],
    fast_sd: float,
    jit_sd: float,
    jit_tau: float,
    amp: float = 25.0,
    n_runs: int = 80,
    run_len: int = 750,
) -> tuple[float, float, float]:
    """Log-envelope variance, its 0.5 s autocorrelation and the kurtosis of simulated
    steady holds: the generator's carrier at a constant amplitude with a common slow
    jitter, quantised and clipped, scored like the real holds."""
    rng = np.random.default_rng(12345)
    n = n_runs * run_len
    h = np.asarray(taps, dtype=float) / np.sqrt(np.sum(np.square(taps)))
    w = rng.standard_normal((n + 2, S.N_CHANNELS))
    z = np.asarray(sum(h[j] * w[2 - j : 2 - j + n] for j in range(3)))
    z = z @ S.circulant_sqrt(corr)
    m = np.exp(fast_sd * rng.standard_normal(z.shape) - fast_sd**2)
    phi = float(np.exp(-1.0 / (S.RAW_RATE_HZ * jit_tau)))
    u = lfilter([np.sqrt(1 - phi * phi)], [1.0, -phi], rng.standard_normal(n))
    j = np.exp(jit_sd * u - jit_sd**2)[:, None]
    x = np.clip(np.round(amp * j * m * z), CLIP_LO, CLIP_HI)
    runs = [(i * run_len, (i + 1) * run_len) for i in range(n_runs)]
    v, a = _log_envelope_stats(x, runs)
    return v, a, kurtosis(x, runs)


def _rest_log_envelope_stats(emg: np.ndarray) -> tuple[float, float]:
    """Median over channels of the variance of the log firmware envelope of a rest file,
    and of its autocorrelation at 1 s (50 frames)."""
    fr, _ = envelope_frames(emg)
    le = np.log(np.maximum(fr, 1.0))
    le -= le.mean(axis=0)
    var = np.mean(le**2, axis=0)
    ac = [np.corrcoef(le[:-50, c], le[50:, c])[0, 1] for c in range(le.shape[1])]
    return float(np.median(var)), float(np.median(np.nan_to_num(ac)))


def _simulate_rest(jit_sd: float, jit_tau: float, n_sets: int = 12) -> tuple[float, float]:
    """Rest statistics of simulated floors (the generator's floor model at rest, with a
    common slow jitter of log-sd `jit_sd`); medians over `n_sets` electrode sets."""
    rng = np.random.default_rng(54321)
    n = FILE_SAMPLES
    vs, acs = [], []
    for _ in range(n_sets):
        rest = S.REST_RMS_MEDIAN * np.exp(S.REST_RMS_LOG_SD * rng.standard_normal(S.N_CHANNELS))
        floor = np.sqrt(np.clip(rest**2 - S.WHITE_RMS**2 - 1 / 12, 0.0, None))
        w = rng.standard_normal((n + 2, S.N_CHANNELS))
        taps = S.unit_taps(S.CARRIER_TAPS)
        z = np.asarray(sum(taps[j] * w[2 - j : 2 - j + n] for j in range(3)))
        z = z @ S.circulant_sqrt(S.CARRIER_CORR_BY_DISTANCE)
        m = np.exp(S.FAST_LOG_SD * rng.standard_normal(z.shape) - S.FAST_LOG_SD**2)
        phi = float(np.exp(-1.0 / (S.RAW_RATE_HZ * jit_tau)))
        u = lfilter([np.sqrt(1 - phi * phi)], [1.0, -phi], rng.standard_normal(n))
        j = np.exp(jit_sd * u - jit_sd**2)[:, None]
        x = floor * j * m * z + S.WHITE_RMS * rng.standard_normal(z.shape) + S.DC_OFFSET
        v, a = _rest_log_envelope_stats(np.clip(np.round(x), CLIP_LO, CLIP_HI))
        vs.append(v)
        acs.append(a)
    return float(np.median(vs)), float(np.median(acs))


def repetition_spread(sessions: dict[str, Session]) -> float:
    """Median over gesture files of the log-sd of the per-hold active RMS per electrode
    around the file's mean profile, each hold's common scale removed (electrodes well
    above the floor in every hold only)."""
    out = []
    for sess in sessions.values():
        floor = channel_rms(sess[REST_FILE][0])
        for f in (OPEN_FILE, CLOSE_FILE):
            emg, intent = sess[f]
            r = np.array([channel_rms(emg[a:b]) for a, b in steady_runs(intent)])
            act = np.sqrt(np.maximum(r**2 - floor**2, (0.1 * floor) ** 2))
            ok = (act > 2 * floor).all(axis=0)
            if ok.sum() < 2 or r.shape[0] < 2:
                continue
            lg = np.log(act[:, ok])
            lg = lg - lg.mean(axis=0)
            lg = lg - lg.mean(axis=1, keepdims=True)
            dof = (lg.shape[0] - 1) * (lg.shape[1] - 1)
            out.append(float(np.sqrt(np.sum(lg**2) / dof)))
    return float(np.median(out))


def onset_pattern_spread(sessions: dict[str, Session]) -> float:
    """Median over holds of the sd across electrodes of log(RMS 0.4..1.2 s / RMS
    3..4.75 s after the label change), electrodes at least 4x the floor."""
    out = []
    for sess in sessions.values():
        floor = channel_rms(sess[REST_FILE][0])
        for f in (OPEN_FILE, CLOSE_FILE):
            emg, intent = sess[f]
            for a, b, v in segments(intent):
                if v == RELAX or b - a < 990:
                    continue
                early = channel_rms(emg[a + 80 : a + 240])
                late = channel_rms(emg[a + 600 : a + 950])
                ok = late > 4 * floor
                if ok.sum() >= 3:
                    out.append(float(np.std(np.log(early[ok] / late[ok]))))
    return float(np.median(out))


def release_burst_ratio(sessions: dict[str, Session]) -> float:
    """Median over rest periods in the gesture files of RMS(0.2..1 s after the relax label)
    / RMS(2..4.75 s) on the electrode most specific to the other gesture of the session."""
    out = []
    for sess in sessions.values():
        prof = {
            f: channel_rms(_take(sess[f][0], steady_runs(sess[f][1])))
            for f in (OPEN_FILE, CLOSE_FILE)
        }
        for f, other in ((OPEN_FILE, CLOSE_FILE), (CLOSE_FILE, OPEN_FILE)):
            c = int(np.argmax(prof[other] / prof[f]))
            emg, intent = sess[f]
            for a, b, v in segments(intent):
                if v != RELAX or a == 0 or b - a < 990:
                    continue
                burst = channel_rms(emg[a + 40 : a + 200])[c]
                late = channel_rms(emg[a + 400 : a + 950])[c]
                out.append(burst / late)
    return float(np.median(out))


def fit_dynamics(
    sessions: dict[str, Session], real: Sequence[SessionStats] | None = None
) -> dict[str, float | tuple[float, ...]]:
    """Healthy reaction and release delays, onset overshoot and the gain correction, by
    comparing the real sessions with generated ones that lack the effect."""
    real = list(real) if real is not None else all_stats(sessions)
    out: dict[str, float | tuple[float, ...]] = {}
    # delays: real median minus the generator's with no reaction delay / release extra
    base = all_stats(synthetic_population(reaction_median_s=1e-6, release_extra_s=0.0))
    on = float(np.median([s.onset_s for s in real]) - np.median([s.onset_s for s in base]))
    rel = float(np.median([s.release_s for s in real]) - np.median([s.release_s for s in base]))
    out["HEALTHY_REACTION_MEDIAN_S"] = on
    out["RELEASE_EXTRA_S"] = rel - on
    # overshoot: real onset profile over the generator's profile without overshoot
    p_real = onset_profile(sessions)
    p_gen = onset_profile(synthetic_population(overshoot=0.0))
    ratio = p_real / np.maximum(p_gen, 1e-3)
    t_on = on  # the overshoot starts with the realised onset
    ok = PROFILE_T_S >= float(np.median([s.onset_s for s in real])) + 0.15

    def resid(p: np.ndarray) -> np.ndarray:
        c, g, tau = p
        return ratio[ok] - c * (1 + g * np.exp(-(PROFILE_T_S[ok] - t_on) / tau))

    c, g, tau = least_squares(
        resid, np.array([1.0, 0.5, 1.0]), bounds=([0.5, 0.0, 0.05], [2.0, 3.0, 10.0])
    ).x
    out["OVERSHOOT"] = float(g)
    out["OVERSHOOT_TAU_S"] = float(tau)
    # pattern variability between repetitions: real spread less the generator's own
    # estimation noise without it
    r_real = repetition_spread(sessions)
    r_gen0 = repetition_spread(synthetic_population(repetition_log_sd=0.0))
    out["REPETITION_LOG_SD"] = float(np.sqrt(max(r_real**2 - r_gen0**2, 0.0)))
    # onset-burst pattern: spread^2 ~ s0^2 + (k sd)^2, k from a probe run at sd = 0.3
    o_real = onset_pattern_spread(sessions)
    o_0 = onset_pattern_spread(synthetic_population(onset_pattern_log_sd=0.0))
    o_p = onset_pattern_spread(synthetic_population(onset_pattern_log_sd=0.3))
    k_b = np.sqrt(max(o_p**2 - o_0**2, 1e-6)) / 0.3
    out["ONSET_PATTERN_LOG_SD"] = float(np.sqrt(max(o_real**2 - o_0**2, 0.0)) / k_b)
    out["_onset_spread_real_gen0"] = (o_real, o_0)
    # release burst: secant iterations on the burst ratio
    b_real = release_burst_ratio(sessions)
    xs = [0.0, 0.5]
    ys = [release_burst_ratio(synthetic_population(release_burst=x)) for x in xs]
    for _ in range(3):
        x_new = xs[-1] + (b_real - ys[-1]) * (xs[-1] - xs[-2]) / (ys[-1] - ys[-2] + 1e-9)
        xs.append(float(np.clip(x_new, 0.0, 3.0)))
        ys.append(release_burst_ratio(synthetic_population(release_burst=xs[-1])))
    out["RELEASE_BURST"] = xs[-1]
    out["_release_burst_ratio_real_gen"] = (b_real, ys[-1])
    out["_onset_profile_real"] = tuple(float(v) for v in p_real)
    out["_onset_profile_gen_no_overshoot"] = tuple(float(v) for v in p_gen)
    return out


# ------------------------------------------------------------------------------- main


def _num(v: float | tuple[float, ...]) -> float:
    if isinstance(v, tuple):
        raise TypeError(f"expected a number, got {v!r}")
    return float(v)


def _fmt(v: object) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def comparison_rows(
    real: Sequence[SessionStats], gen: Sequence[SessionStats]
) -> list[tuple[str, str, str]]:
    """(statistic, real, generated) rows of the calibration table."""

    def q(stats: Sequence[SessionStats], f: str) -> str:
        return "/".join(f"{v:.1f}" for v in pooled_rms_quantiles(stats, f))

    def rng_(vals: Iterable[float], fmt: str = "{:.3f}") -> str:
        a = np.asarray(list(vals), dtype=float)
        return (fmt + " [" + fmt + ".." + fmt + "]").format(np.median(a), a.min(), a.max())

    rows = [
        ("rest RMS q10/50/90", q(real, "rest_rms"), q(gen, "rest_rms")),
        ("open RMS q10/50/90", q(real, "open_rms"), q(gen, "open_rms")),
        ("close RMS q10/50/90", q(real, "close_rms"), q(gen, "close_rms")),
        (
            "gesture/rest ratio",
            rng_((s.ratio for s in real), "{:.2f}"),
            rng_((s.ratio for s in gen), "{:.2f}"),
        ),
        (
            "acf lag 1 (gesture)",
            rng_(s.acf_gesture[0] for s in real),
            rng_(s.acf_gesture[0] for s in gen),
        ),
        (
            "acf lag 2 (gesture)",
            rng_(s.acf_gesture[1] for s in real),
            rng_(s.acf_gesture[1] for s in gen),
        ),
        ("acf lag 1 (rest)", rng_(s.acf_rest[0] for s in real), rng_(s.acf_rest[0] for s in gen)),
        (
            "kurtosis (gesture)",
            rng_((s.kurtosis for s in real), "{:.2f}"),
            rng_((s.kurtosis for s in gen), "{:.2f}"),
        ),
        (
            "raw corr, adjacent",
            rng_(corr_by_distance(s.raw_corr)[1] for s in real),
            rng_(corr_by_distance(s.raw_corr)[1] for s in gen),
        ),
        (
            "env corr, mean off-diag",
            rng_(s.env_corr[~np.eye(8, dtype=bool)].mean() for s in real),
            rng_(s.env_corr[~np.eye(8, dtype=bool)].mean() for s in gen),
        ),
        (
            "clip rate open",
            rng_((s.clip_open for s in real), "{:.4f}"),
            rng_((s.clip_open for s in gen), "{:.4f}"),
        ),
        (
            "clip rate close",
            rng_((s.clip_close for s in real), "{:.4f}"),
            rng_((s.clip_close for s in gen), "{:.4f}"),
        ),
        (
            "env rest q50",
            rng_((s.env_rest[1] for s in real), "{:.0f}"),
            rng_((s.env_rest[1] for s in gen), "{:.0f}"),
        ),
        (
            "env gesture q50",
            rng_((s.env_gesture[1] for s in real), "{:.0f}"),
            rng_((s.env_gesture[1] for s in gen), "{:.0f}"),
        ),
        (
            "env gesture q90",
            rng_((s.env_gesture[2] for s in real), "{:.0f}"),
            rng_((s.env_gesture[2] for s in gen), "{:.0f}"),
        ),
        (
            "onset delay s",
            rng_((s.onset_s for s in real), "{:.2f}"),
            rng_((s.onset_s for s in gen), "{:.2f}"),
        ),
        (
            "release delay s",
            rng_((s.release_s for s in real), "{:.2f}"),
            rng_((s.release_s for s in gen), "{:.2f}"),
        ),
    ]
    for field in ("raw_corr", "env_corr"):
        rows.append(
            (
                f"{field} dist (between participants / gen-real)",
                rng_(between_participant_distances(real, field), "{:.2f}"),
                rng_(cross_distances(gen, real, field), "{:.2f}"),
            )
        )
    return rows


def main() -> None:
    sessions = real_sessions()
    real = all_stats(sessions)
    dyn = fit_dynamics(sessions, real)
    os_ = (
        _num(dyn["OVERSHOOT"]),
        _num(dyn["OVERSHOOT_TAU_S"]),
        _num(dyn["HEALTHY_REACTION_MEDIAN_S"]),
    )
    fit = fit_population(sessions, overshoot=os_)
    fit.update(dyn)
    print("Population constants re-measured from", DATA)
    print("(_names are diagnostics; gains are hold levels, i.e. divided by the overshoot factor)")
    print(f"{'constant':28s} {'measured':>34s} {'in hil/subjects.py':>34s}")
    for name, v in fit.items():
        cur = getattr(S, name, None)
        print(f"{name:28s} {_fmt(v):>34s} {_fmt(cur) if cur is not None else '':>34s}")
    gen = all_stats(synthetic_population())
    stroke = [
        session_stats(sid, synthetic_session(subj, seed=7)) for sid, subj in S.subjects().items()
    ]
    print("\nStatistics: median [min..max] over sessions (RMS: pooled channel quantiles)")
    print(f"{'statistic':48s} {'real (12 sessions)':>28s} {'healthy generator (12)':>28s}")
    for name, r, g in comparison_rows(real, gen):
        print(f"{name:48s} {r:>28s} {g:>28s}")
    print("\nPaper subjects (stroke effects on top; not expected to match healthy data)")
    print(
        f"{'subject':8s} {'rest RMS q50':>12s} {'open q50':>9s} {'close q50':>9s} "
        f"{'ratio':>6s} {'acf1':>6s} {'clip':>7s}"
    )
    for s in stroke:
        print(
            f"{s.name:8s} {np.median(s.rest_rms):12.1f} {np.median(s.open_rms):9.1f} "
            f"{np.median(s.close_rms):9.1f} {s.ratio:6.2f} {s.acf_gesture[0]:6.3f} "
            f"{(s.clip_open + s.clip_close) / 2:7.4f}"
        )


if __name__ == "__main__":
    main()
