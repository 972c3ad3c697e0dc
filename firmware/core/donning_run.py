"""The donning calibration itself (core.donning says what it is for): the statistics of
each phase, the estimate of the map against the training's reference, and the device's
own cue procedure. Loaded for a calibration (and by the host), not for every boot."""
from array import array

from core.donning import (
    CHANNELS,
    CLOSE,
    GAIN_MAX,
    GAIN_MIN,
    GAIN_MODES,
    GAIN_ONE,
    MEAN_SCALE,
    OPEN,
    PROCEDURE,
    REST,
    SKIP_MS,
    ChannelMap,
    check_means,
    stored_map,
)
from core.ticks import diff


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
    (-1 if none), for the armband's vibration and the event log."""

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
        except (OSError, ValueError) as e:  # the flash refused, or the schema did
            return cm, "W", "shift %d gains %s, not saved: %r" % (cm.shift, list(cm.gains), e)
        return cm, "I", "shift %d gains %s" % (cm.shift, list(cm.gains))
