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

from core.ticks import diff

CHANNELS = const(8)
GAIN_SHIFT = const(8)
GAIN_ONE = const(256)
GAIN_MIN = const(64)  # 1/4
GAIN_MAX = const(1024)  # 4
MEAN_SCALE = const(16)  # statistics are mean |x| in 1/16
SAMPLE_MAX = const(32767)  # a mapped sample stays inside the feature rings' 16 bits
REST = const(0)
OPEN = const(1)
CLOSE = const(2)
PHASE_NAMES = ("rest", "open", "close")
GAIN_MODES = ("none", "global", "channel")
# the device's own cue: (phase, ms); each phase's first SKIP_MS are the reaction to it
PROCEDURE = ((REST, 3000), (OPEN, 3000), (REST, 2000), (CLOSE, 3000), (REST, 1000))
SKIP_MS = const(500)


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


class Stats:
    """Sums of |x| per channel and sample counts for the rest, open and close phases."""

    def __init__(self):
        self.sums = array("l", [0] * (3 * CHANNELS))
        self.counts = array("l", [0] * 3)

    def add(self, sample, phase):
        base = phase * CHANNELS
        sums = self.sums
        for c in range(CHANNELS):
            v = sample[c]
            sums[base + c] += v if v >= 0 else -v
        self.counts[phase] += 1

    def means(self):
        """[rest, open, close], each 8 ints: mean |x| in 1/16 (empty phase: None)."""
        return [self._mean(p) for p in range(3)]

    def _mean(self, p):
        n = self.counts[p]
        if n == 0:
            return None
        base = p * CHANNELS
        return [(self.sums[base + c] * MEAN_SCALE + n // 2) // n for c in range(CHANNELS)]


def _active(m, phase):
    rest = m[REST]
    return [max(0, m[phase][c] - rest[c]) for c in range(CHANNELS)]


def _order():
    """Rotations by size: 0, 1, 7, 2, 6, ... (ties go to the smaller rotation)."""
    out = [0]
    for k in range(1, CHANNELS // 2 + 1):
        out.append(k)
        if CHANNELS - k != k:
            out.append(CHANNELS - k)
    return out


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


def estimate(ref, new, gain_mode="channel", rotate=True):
    """ChannelMap taking the donning `new` (Stats.means()) to the training's `ref`."""
    check_means(ref, "reference")
    check_means(new, "donning")
    if gain_mode not in GAIN_MODES:
        raise ValueError("gain mode must be none, global or channel")
    phases = [OPEN] + ([CLOSE] if ref[CLOSE] is not None and new[CLOSE] is not None else [])
    ra = [_active(ref, p) for p in phases]
    na = [_active(new, p) for p in phases]
    shift = 0
    if rotate:
        best = -1
        for r in _order():
            score = 0
            for k in range(len(phases)):
                a = ra[k]
                b = na[k]
                for c in range(CHANNELS):
                    score += a[c] * b[(c + r) % CHANNELS]
            if score > best:
                best = score
                shift = r
    if gain_mode == "none":
        return ChannelMap(shift)
    # active level: mean |x| over the active phases (not less rest: the gain of an
    # electrode scales its noise floor too)
    ref_act = [sum(ref[p][c] for p in phases) for c in range(CHANNELS)]
    new_act = [sum(new[p][(c + shift) % CHANNELS] for p in phases) for c in range(CHANNELS)]
    if gain_mode == "global":
        g = _ratio(sum(ref_act), sum(new_act))
        return ChannelMap(shift, [g] * CHANNELS)
    return ChannelMap(shift, [_ratio(ref_act[c], new_act[c]) for c in range(CHANNELS)])


def _ratio(a, b):
    if b <= 0:
        return GAIN_MAX if a > 0 else GAIN_ONE
    g = (a * GAIN_ONE + b // 2) // b
    return GAIN_MIN if g < GAIN_MIN else (GAIN_MAX if g > GAIN_MAX else g)


class Procedure:
    """The device's own cue: rest, open, rest, close, rest (PROCEDURE), timed from the
    first sample. `feed` takes every raw sample (or mode 0x01 frame) with its time and
    returns True once the last phase is over; `cue` then says which phase was entered
    (-1 if none), for the LED or the armband's vibration."""

    def __init__(self):
        self.stats = Stats()
        ends = []
        t = 0
        for _, ms in PROCEDURE:
            t += ms * 1000
            ends.append(t)
        self._ends = ends
        self._start = None
        self._k = 0
        self.cue = -1
        self.done = False

    def feed(self, sample, t_us):
        if self._start is None:
            self._start = t_us
            self.cue = PROCEDURE[0][0]
        elapsed = diff(t_us, self._start)
        k = self._k
        while k < len(self._ends) and elapsed >= self._ends[k]:
            k += 1
            if k < len(PROCEDURE):
                self.cue = PROCEDURE[k][0]
        self._k = k
        if k >= len(self._ends):
            self.done = True
            return True
        begin = self._ends[k - 1] if k else 0
        if elapsed - begin >= SKIP_MS * 1000:
            self.stats.add(sample, PROCEDURE[k][0])
        return False

    def take_cue(self):
        c = self.cue
        self.cue = -1
        return c


class Run(Procedure):
    """The donning calibration at boot against the loaded model's reference."""

    def __init__(self, reference, gain_mode="channel", rotate=True):
        Procedure.__init__(self)
        self.reference = reference
        self.gain_mode = gain_mode
        self.rotate = rotate

    def finish(self, root, cfg, model_id):
        """(ChannelMap, log level, text); the map is saved to config.json for this model
        and the one-shot flag cleared. A calibration that failed keeps the previous map."""
        from core import config

        try:
            cm = estimate(self.reference, self.stats.means(), self.gain_mode, self.rotate)
        except ValueError as e:
            old = stored_map(cfg, model_id)
            return old, "W", "calibration failed (%s); %s" % (
                e, "previous map kept" if old is not None else "uncalibrated")
        changes = cm.as_config()
        changes["donning_model"] = model_id
        changes["donning_at_boot"] = False
        cfg.update(changes)
        try:
            config.save(root, changes)
        except OSError as e:
            return cm, "W", "shift %d gains %s, not saved: %r" % (cm.shift, list(cm.gains), e)
        return cm, "I", "shift %d gains %s" % (cm.shift, list(cm.gains))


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
            run = Run(ref, opts.get("gains", "channel"), opts.get("rotate", True))
            text = "calibrating: rest, open, rest, close"
    elif cm is not None:
        text = "shift %d gains %s" % (cm.shift, list(cm.gains))
    if cm is not None and cm.identity:
        cm = None
    return cm, run, text
