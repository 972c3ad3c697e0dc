"""Donning calibration: a new donning meets the model the way the training donning did.

Taking the armband off and putting it back on changes two things the forest's thresholds
are sensitive to: the gain of each electrode (skin contact) and which pod sits over which
muscle (the 8 pods ring the forearm, so a rotation is a circular shift of the channels).
A short calibration at each donning -- a few seconds of rest, one open and one close, cued
by the device itself or by the host -- measures the mean |x| of every channel in each
phase. Against the same figures of the training session (the package's manifest,
"reference"), it gives

    shift  s = argmax_r  sum_c ref_open[c] * new_open[c+r] + ref_close[c] * new_close[c+r]
           (activity above rest; indices mod 8; ties to the smallest rotation), and
    gains  g_c = ref_active[c] / new_active[c+s],  active = (open + close) / 2,
           per channel ("channel") or one for all ("global"), clamped to 1/4..4,

and every sample is then mapped before the features:  x'_c = g_c * x_{c+s}  (ChannelMap).
Integers throughout (means in 1/16, gains in 1/256), so host and device agree exactly.
The training session itself is the identity map.
"""
from array import array

from micropython import const

CHANNELS = const(8)
GAIN_SHIFT = const(8)
GAIN_ONE = const(256)
GAIN_MIN = const(64)  # 1/4
GAIN_MAX = const(1024)  # 4
MEAN_SCALE = const(16)  # statistics are mean |x| in 1/16
SAMPLE_MAX = const(65535)  # |mapped sample|: the feature rings' 16 bits, and mode 0x01's range
REST = const(0)
OPEN = const(1)
CLOSE = const(2)
PHASE_NAMES = ("rest", "open", "close")
GAIN_MODES = ("none", "global", "channel")
# the device's own cue: (phase, ms); each phase's first SKIP_MS are the reaction to it
PROCEDURE = ((REST, 3000), (OPEN, 3000), (REST, 2000), (CLOSE, 3000), (REST, 1000))
SKIP_MS = const(500)
# the statistics, the estimate and the cue procedure are in core.donning_run (loaded for
# a calibration only)


class ChannelMap:
    """x'_c = g_c * x_{(c + shift) mod 8} / 256, rounded half away from zero."""

    def __init__(self, shift=0, gains=None):
        if not isinstance(shift, int) or not 0 <= shift < CHANNELS:
            raise ValueError("donning shift must be 0..7")
        if gains is None or len(gains) == 0:
            gains = [GAIN_ONE] * CHANNELS
        if len(gains) != CHANNELS:
            raise ValueError("donning gains: one per channel")
        for g in gains:
            if not isinstance(g, int) or not GAIN_MIN <= g <= GAIN_MAX:
                raise ValueError("donning gain %r outside 64..1024 (1/256)" % (g,))
        self.shift = shift
        self.gains = array("l", gains)
        self._src = array("B", [(c + shift) % CHANNELS for c in range(CHANNELS)])
        self.identity = shift == 0 and all(g == GAIN_ONE for g in gains)
        self.out = array("l", [0] * CHANNELS)

    def apply(self, sample):
        """The mapped sample (a reused array), or `sample` itself for the identity."""
        if self.identity:
            return sample
        out = self.out
        src = self._src
        gains = self.gains
        for c in range(CHANNELS):
            x = sample[src[c]]
            if x >= 0:
                v = (x * gains[c] + 128) >> GAIN_SHIFT
                out[c] = v if v < SAMPLE_MAX else SAMPLE_MAX
            else:
                v = (-x * gains[c] + 128) >> GAIN_SHIFT
                out[c] = -v if v < SAMPLE_MAX else -SAMPLE_MAX
        return out

    def as_config(self):
        return {"donning_shift": self.shift, "donning_gains": list(self.gains)}


def check_means(m, what):
    if not isinstance(m, (list, tuple)) or len(m) != 3:
        raise ValueError("%s: [rest, open, close] means" % what)
    for p in range(3):
        row = m[p]
        if row is None:
            if p == CLOSE:
                continue  # no close phase: rotation and gains from the open alone
            raise ValueError("%s: no %s phase" % (what, PHASE_NAMES[p]))
        if len(row) != CHANNELS or any(not isinstance(v, int) or v < 0 for v in row):
            raise ValueError("%s: %s means must be 8 non-negative integers" % (
                what, PHASE_NAMES[p]))


def stored_map(cfg, model_id):
    """The map config.json holds for this model (None: none, or measured for another)."""
    if cfg.get("donning_model") != model_id or not model_id:
        return None
    try:
        return ChannelMap(cfg.get("donning_shift", 0), cfg.get("donning_gains") or None)
    except ValueError:
        return None


def at_boot(cfg, manifest):
    """(map, run, text) for a freshly loaded model: the stored map if it was measured for
    this model, and a calibration Run if config asks for one and the model has a
    reference to calibrate against."""
    model_id = manifest.get("model_id", "")
    cm = stored_map(cfg, model_id)
    ref = manifest.get("donning_reference")
    opts = manifest.get("donning") or {}
    run = None
    text = ""
    if cfg.get("donning_at_boot"):
        if ref is None:
            text = "no reference in this model: not calibrating"
        else:
            from core.donning_run import Run  # only for the calibration; dropped after it

            run = Run(ref, opts.get("gains", "channel"), opts.get("rotate", True))
            text = "calibrating: rest, open, rest, close"
    elif cm is not None:
        text = "shift %d gains %s" % (cm.shift, list(cm.gains))
    if cm is not None and cm.identity:
        cm = None
    return cm, run, text
