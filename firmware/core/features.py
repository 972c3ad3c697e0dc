"""Feature extraction: one feature vector psi_t per 50 Hz frame (paper, IV-A), on the
device, from what the armband streams. The host's training and offline evaluation import
this module: one implementation of every feature.

Kinds (the model package's manifest names one in its feature spec, core.featspec):

* `envelope` (mode 0x03, the paper's): per channel the sum of |x| over the last `window`
  raw samples; 8 features.
* `td` (mode 0x03): the classic time-domain set per channel over the last `window` raw
  samples (Hudgins et al. 1993), 32 features, in blocks of 8 channels:
      MAV  sum of |x_i|                                   (mean absolute value x window)
      WL   sum of |x_i - x_{i-1}|                         (waveform length)
      ZC   count of sign changes with |x_i - x_{i-1}| >= deadband       (zero crossings)
      SSC  count of slope-sign changes at x_{i-1}, one of its two slopes >= deadband
  Sums, not means: integers that the forest's thresholds compare exactly everywhere.
* `frame` (mode 0x01, the paper's): the armband's 50 Hz values as they come; 8 features.
* `frame_td` (mode 0x01): the values, their sum and their waveform length over the last
  `window` frames; 24 features. (Zero crossings and slope signs of a rectified envelope
  carry nothing: it is never negative and already smoothed by the armband.)

Mode 0x03 frames come every DECIMATION raw samples (200 Hz -> 50 Hz) once `window`
samples were seen; the vector is refreshed every `step` samples (a multiple of
DECIMATION) and held in between, so the filter downstream always sees 50 Hz.

Every feature is an integer in 0..FEATURE_MAX, the compact forest's 16-bit range
(core.forest): the envelope of int8 samples stays inside it; a sum that a calibrated
donning's gains (core.donning, up to 4x) or a long mode 0x01 window could push past it
saturates there, so host and device still see the same value.

Every extractor keeps running sums over preallocated rings: `push` is O(channels) and
allocates nothing (heap-locked in tests/mp/alloc_cases.py). `push(sample)` returns True
when `frame` holds a new 50 Hz vector; `frame` is reused.
"""
import sys
from array import array

from micropython import const

CHANNELS = const(8)
DECIMATION = const(4)  # 200 Hz raw -> 50 Hz frames
DEFAULT_WINDOW = const(40)  # 200 ms of raw samples: the paper's envelope
FRAME_HZ = const(50)
VERSION = const(2)  # of the definitions above; a package for another version is refused
MAX_WINDOW = const(255)
MAX_FRAME_WINDOW = const(64)
FEATURE_MAX = const(65535)  # core.forest.FEATURE_MAX
MAX_DEADBAND = const(64)
MAX_STEP = const(64)


def _fast():
    """(core.features_viper.td, .frame) on MicroPython where the image has them, else
    Nones."""
    if sys.implementation.name != "micropython":
        return None, None
    try:
        from core.features_viper import frame, td
    except Exception:  # not in this image, or native code for another architecture
        return None, None
    return td, frame


_td_fast, _frame_fast = _fast()


class RawEnvelope:
    """The paper's feature in mode 0x03: per channel the sum of |x| over `window` samples."""

    def __init__(self, window=DEFAULT_WINDOW, step=DECIMATION):
        if window < DECIMATION or window > MAX_WINDOW:
            raise ValueError("envelope window must be 4..255 samples")
        _check_step(step)
        self.window = window
        self.step = step
        self.n_features = CHANNELS
        self._hist = bytearray(window * CHANNELS)  # |x| <= 128 fits a byte
        self._sums = array("l", [0] * CHANNELS)
        self.frame = array("l", [0] * CHANNELS)
        self.reset()

    def reset(self):
        for i in range(len(self._hist)):
            self._hist[i] = 0
        for c in range(CHANNELS):
            self._sums[c] = 0
            self.frame[c] = 0
        self._pos = 0
        self._seen = 0

    # heap-locked in tests/mp/alloc_cases.py
    def push(self, sample):
        """Add one raw sample; True when self.frame holds a new 50 Hz feature vector."""
        base = self._pos * CHANNELS
        sums = self._sums
        hist = self._hist
        for c in range(CHANNELS):
            v = sample[c]
            if v < 0:
                v = -v
            if v > 255:  # a calibrated sample can exceed int8; the byte ring cannot
                v = 255
            sums[c] += v - hist[base + c]
            hist[base + c] = v
        self._pos += 1
        if self._pos == self.window:
            self._pos = 0
        self._seen += 1
        seen = self._seen
        if seen < self.window or seen % DECIMATION:
            return False
        if seen % self.step == 0 or seen - self.window < DECIMATION:
            frame = self.frame
            for c in range(CHANNELS):
                frame[c] = sums[c]
        return True


class RawTD:
    """MAV, WL, ZC and SSC per channel over the last `window` raw samples (mode 0x03).

    frame = [MAV_0..7, WL_0..7, ZC_0..7, SSC_0..7]. The slope-sign change counted at
    sample i is the one at x_{i-1} (it needs x_i), so the SSC window lags one sample.
    Samples before the stream count as 0."""

    def __init__(self, window=24, deadband=2, step=DECIMATION):
        if window < DECIMATION or window > MAX_WINDOW:
            raise ValueError("td window must be 4..255 samples")
        if deadband < 0 or deadband > MAX_DEADBAND:
            raise ValueError("td deadband must be 0..64")
        _check_step(step)
        self.window = window
        self.deadband = deadband
        self.step = step
        self.n_features = 4 * CHANNELS
        n = window * CHANNELS
        self._abs = array("H", [0] * n)  # |x| and |dx| of a calibrated sample fit 16 bits
        self._dif = array("H", [0] * n)
        self._flags = bytearray(n)  # bit 0 zero crossing, bit 1 slope-sign change
        # "i": 4 bytes on every build (core.features_viper reads them as 32-bit words)
        self._prev = array("i", [0] * CHANNELS)
        self._prev2 = array("i", [0] * CHANNELS)
        self._sums = array("i", [0] * (4 * CHANNELS))
        self.frame = array("l", [0] * (4 * CHANNELS))
        self.reset()

    def reset(self):
        for i in range(len(self._abs)):
            self._abs[i] = 0
            self._dif[i] = 0
            self._flags[i] = 0
        for c in range(CHANNELS):
            self._prev[c] = 0
            self._prev2[c] = 0
        for k in range(4 * CHANNELS):
            self._sums[k] = 0
            self.frame[k] = 0
        self._pos = 0
        self._seen = 0

    # heap-locked in tests/mp/alloc_cases.py and tests/mp/features_viper_cases.py
    def push(self, sample):
        """Add one raw sample; True when self.frame holds a new 50 Hz feature vector.

        An array (core.myo's and core.donning's array("l")) goes through
        core.features_viper where the image has it; anything else, and CPython, through
        the bytecode loop. Same sums either way."""
        base = self._pos * CHANNELS
        if _td_fast is not None and type(sample) is array:
            _td_fast(sample, base, self.deadband, self._prev, self._prev2, self._sums,
                     self._abs, self._dif, self._flags)
        else:
            self._add(sample, base)
        self._pos += 1
        if self._pos == self.window:
            self._pos = 0
        self._seen += 1
        seen = self._seen
        if seen < self.window or seen % DECIMATION:
            return False
        if seen % self.step == 0 or seen - self.window < DECIMATION:
            if _frame_fast is not None:
                _frame_fast(self._sums, self.frame)
            else:
                sums = self._sums
                frame = self.frame
                for k in range(4 * CHANNELS):
                    v = sums[k]
                    frame[k] = v if v < FEATURE_MAX else FEATURE_MAX
        return True

    def _add(self, sample, base):
        """The bytecode channel loop of push (core.features_viper.td in native code)."""
        sums = self._sums
        ab = self._abs
        df = self._dif
        fl = self._flags
        prev = self._prev
        prev2 = self._prev2
        t = self.deadband
        for c in range(CHANNELS):
            x = sample[c]
            p1 = prev[c]
            d = x - p1  # slope out of p1
            e = p1 - prev2[c]  # slope into p1
            a = x if x >= 0 else -x
            ad = d if d >= 0 else -d
            ae = e if e >= 0 else -e
            if a > 65535:
                a = 65535
            if ad > 65535:
                ad = 65535
            f = 0
            if ((x > 0 and p1 < 0) or (x < 0 and p1 > 0)) and ad >= t:
                f = 1
            if ((e > 0 and d < 0) or (e < 0 and d > 0)) and (ad >= t or ae >= t):
                f |= 2
            i = base + c
            old = fl[i]
            sums[c] += a - ab[i]
            sums[CHANNELS + c] += ad - df[i]
            sums[2 * CHANNELS + c] += (f & 1) - (old & 1)
            sums[3 * CHANNELS + c] += (f >> 1) - (old >> 1)
            ab[i] = a
            df[i] = ad
            fl[i] = f
            prev2[c] = p1
            prev[c] = x


class FrameValues:
    """Mode 0x01 as the paper uses it: the armband's 8 values are the features."""

    def __init__(self):
        self.window = 1
        self.step = 1
        self.n_features = CHANNELS
        self.frame = array("l", [0] * CHANNELS)

    def reset(self):
        for c in range(CHANNELS):
            self.frame[c] = 0

    def push(self, values):
        frame = self.frame
        for c in range(CHANNELS):
            frame[c] = values[c]
        return True


class FrameTD:
    """Mode 0x01: the values, their sum and their waveform length over `window` frames.

    frame = [value_0..7, SUM_0..7, WL_0..7]; emitted from the `window`-th frame on."""

    def __init__(self, window=5):
        if window < 2 or window > MAX_FRAME_WINDOW:
            raise ValueError("frame_td window must be 2..64 frames")
        self.window = window
        self.step = 1
        self.n_features = 3 * CHANNELS
        n = window * CHANNELS
        self._val = array("l", [0] * n)
        self._dif = array("l", [0] * n)
        self._prev = array("l", [0] * CHANNELS)
        self._sums = array("l", [0] * (2 * CHANNELS))
        self.frame = array("l", [0] * (3 * CHANNELS))
        self.reset()

    def reset(self):
        for i in range(len(self._val)):
            self._val[i] = 0
            self._dif[i] = 0
        for c in range(CHANNELS):
            self._prev[c] = 0
        for k in range(2 * CHANNELS):
            self._sums[k] = 0
        for k in range(3 * CHANNELS):
            self.frame[k] = 0
        self._pos = 0
        self._seen = 0

    def push(self, values):
        base = self._pos * CHANNELS
        sums = self._sums
        val = self._val
        dif = self._dif
        prev = self._prev
        frame = self.frame
        first = self._seen == 0
        for c in range(CHANNELS):
            v = values[c]
            d = 0 if first else v - prev[c]
            if d < 0:
                d = -d
            i = base + c
            sums[c] += v - val[i]
            sums[CHANNELS + c] += d - dif[i]
            val[i] = v
            dif[i] = d
            prev[c] = v
        self._pos += 1
        if self._pos == self.window:
            self._pos = 0
        self._seen += 1
        if self._seen < self.window:
            return False
        for c in range(CHANNELS):
            v = sums[c]
            d = sums[CHANNELS + c]
            frame[c] = values[c]
            frame[CHANNELS + c] = v if v < FEATURE_MAX else FEATURE_MAX
            frame[2 * CHANNELS + c] = d if d < FEATURE_MAX else FEATURE_MAX
        return True


def _check_step(step):
    if step < DECIMATION or step > MAX_STEP or step % DECIMATION:
        raise ValueError("step must be a multiple of 4 samples, 4..64")


def run(extractor, samples):
    """Host helper: every feature vector `extractor` emits for a sequence of samples
    (raw samples or mode 0x01 frames). Returns (frames, last_index): frames[k] was emitted
    after samples[last_index[k]]. The extractor is reset first."""
    extractor.reset()
    frames = []
    last = []
    push = extractor.push
    frame = extractor.frame
    for i, s in enumerate(samples):
        if push(s):
            frames.append(list(frame))
            last.append(i)
    return frames, last


def raw_to_frames(samples, window=DEFAULT_WINDOW):
    """Host helper: every feature vector RawEnvelope emits for a sequence of samples.

    Returns (frames, last_index): frames[k] was emitted after samples[last_index[k]].
    """
    return run(RawEnvelope(window), samples)
