"""The feature spec a model package's manifest carries (core.features' kinds, windows,
step, deadband), and the extractor it asks for: `from_spec` builds it or says why this
device cannot. Used at boot by core.modelpkg (and unloaded with it) and by the host."""
from micropython import const

from core.features import (
    CHANNELS,
    DECIMATION,
    DEFAULT_WINDOW,
    FRAME_HZ,
    VERSION,
    FrameTD,
    FrameValues,
    RawEnvelope,
    RawTD,
)

ENVELOPE = "envelope"
TD = "td"
FRAME = "frame"
FRAME_TD = "frame_td"
EMG_RAW = const(0x03)
EMG_FILTERED = const(0x01)
MODE_OF = {ENVELOPE: EMG_RAW, TD: EMG_RAW, FRAME: EMG_FILTERED, FRAME_TD: EMG_FILTERED}
BLOCKS = {ENVELOPE: ("mav",), TD: ("mav", "wl", "zc", "ssc"), FRAME: ("value",),
          FRAME_TD: ("value", "sum", "wl")}


def n_features(kind):
    return len(BLOCKS[kind]) * CHANNELS


def spec(kind, window=None, deadband=None, step=None):
    """The manifest's feature spec for one extractor (what `from_spec` builds)."""
    if kind not in MODE_OF:
        raise ValueError("unknown feature kind %r" % (kind,))
    raw = MODE_OF[kind] == EMG_RAW
    if window is None:
        window = {ENVELOPE: DEFAULT_WINDOW, TD: 24, FRAME_TD: 5}.get(kind, 1)
    s = {"emg_mode": MODE_OF[kind], "rate_hz": FRAME_HZ, "channels": list(range(CHANNELS)),
         "kind": kind, "version": VERSION, "n_features": n_features(kind),
         "window": window, "step": (DECIMATION if step is None else step) if raw else 1}
    if kind == TD:
        s["deadband"] = 2 if deadband is None else deadband
    if kind == ENVELOPE:
        s["envelope_window"] = window  # the name format-2 packages before VERSION 2 used
    return s


def default_kind(emg_mode):
    return ENVELOPE if emg_mode == EMG_RAW else FRAME


def from_spec(s, emg_mode):
    """The extractor a manifest's feature spec asks for, or ValueError saying why this
    device cannot compute it. A spec without `kind` (packages made before VERSION 2) is
    the paper's feature of its EMG mode."""
    if not isinstance(s, dict):
        raise ValueError("manifest has no feature spec")
    if s.get("emg_mode") != emg_mode:
        raise ValueError("model wants EMG mode %r, device runs %r" % (s.get("emg_mode"),
                                                                       emg_mode))
    if s.get("rate_hz") != FRAME_HZ:
        raise ValueError("model wants %r Hz frames, device makes %d" % (s.get("rate_hz"),
                                                                         FRAME_HZ))
    if s.get("channels") != list(range(CHANNELS)):
        raise ValueError("model wants channel order %r" % (s.get("channels"),))
    kind = s.get("kind", default_kind(emg_mode))
    if kind not in MODE_OF:
        raise ValueError("unknown feature kind %r" % (kind,))
    if MODE_OF[kind] != emg_mode:
        raise ValueError("feature kind %s needs EMG mode %r" % (kind, MODE_OF[kind]))
    if "kind" in s and s.get("version") != VERSION:
        raise ValueError("feature definitions v%r, device has v%d" % (s.get("version"),
                                                                       VERSION))
    n = s.get("n_features", n_features(kind))
    if n != n_features(kind):
        raise ValueError("%s makes %d features, model wants %r" % (kind, n_features(kind), n))
    window = s.get("window", s.get("envelope_window"))
    step = s.get("step", DECIMATION)
    for name, v in (("window", window), ("step", step)):
        if kind != FRAME and not isinstance(v, int):
            raise ValueError("feature %s %r is not an integer" % (name, v))
    if kind == ENVELOPE:
        if "window" in s and s.get("envelope_window", window) != window:
            raise ValueError("feature window %r and envelope_window %r differ" % (
                window, s.get("envelope_window")))
        return RawEnvelope(window, step)
    if kind == TD:
        deadband = s.get("deadband")
        if not isinstance(deadband, int):
            raise ValueError("td deadband %r is not an integer" % (deadband,))
        return RawTD(window, deadband, step)
    if kind == FRAME:
        return FrameValues()
    return FrameTD(window)
