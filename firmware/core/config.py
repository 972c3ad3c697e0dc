"""Device configuration: these defaults, overridden by config.json. (The model package's
thresholds and filter window, when it carries them, win over both: they were chosen with
the model.)

config.json is written at calibration/setup (stroke, load cell scale, clinician
overrides). A missing file means defaults; an unreadable one means defaults plus a
CONFIG fault, never a crash.
"""
import json

DEFAULTS = {
    "mode": "emg",  # "emg" | "button" | "host"
    "emg_mode": 0x03,  # Myo EMG mode: 0x01 (50 Hz envelope) or 0x03 (200 Hz raw)
    "envelope_window": 40,  # raw samples per envelope in mode 0x03
    "median_window_s": 0.5,
    "l_open": 600,  # permille
    "l_close": 600,
    "control_hz": 100,
    "stroke_mm": 20.0,
    "calibrate_at_boot": False,  # True: measure the stroke at the next boot (core.calibrate)
    "calib_force_n": 30.0,  # calibration stops at this tendon force: hand open against tone
    "calib_max_mm": 24.0,  # ... or at this retraction (short of the 25 mm mechanical travel)
    "calib_duty": 500,  # permille; its stall force must exceed calib_force_n
    "kp": 300.0,  # permille per mm
    "ki": 600.0,  # permille per mm s
    "kd": 4.0,  # permille per mm/s
    "force_soft_n": 60.0,
    "force_hard_n": 75.0,
    "force_min_n": -15.0,  # a tension load cell reading below this is broken
    "loadcell_counts_per_n": 21894.0,  # calibrated per device; this is the nominal cell
    "loadcell_timeout_ms": 60,
    "tare_samples": 8,
    "emg_timeout_ms": 100,
    "emg_settle_ms": 500,
    "stall_ms": 300,
    "stall_duty": 400,
    "stall_speed_mm_s": 0.5,
    "stall_error_mm": 1.0,
    "fault_clear_ms": 500,
    "release_ms": 2500,
    "log_max_bytes": 65536,
    "myo_address": "",  # hex; empty: scan for the armband's control service
    "actuate": True,  # False: classify and report, motor off (EMG without the orthosis)
    "stream_raw": False,  # also send every raw EMG payload to the host (recording)
    "home_at_boot": True,  # find the extended end stop before anything else (see app)
    "home_duty": 400,
    "home_still_ms": 200,
    "home_timeout_ms": 6000,
    # donning calibration (core.donning): True runs it at the next boot (one-shot: rest,
    # open, rest, close, cued by the armband's vibration and the event log); its map, for
    # this model only
    "donning_at_boot": False,
    "donning_model": "",
    "donning_shift": 0,  # electrodes: channel c + shift reads what the training saw on c
    "donning_gains": [],  # per channel, 1/256 (64..1024); [] = all 256
}

CONFIG_FILE = "config.json"


def load(root):
    """Returns (cfg, error). error is None or a short text for the event log."""
    cfg = dict(DEFAULTS)
    error = None
    try:
        with open(_join(root, CONFIG_FILE)) as f:
            data = json.load(f)
        if not isinstance(data, dict):
            raise ValueError("not an object")
        error = _merge(cfg, data)
    except OSError:
        pass  # no config written yet: defaults
    except Exception as e:  # corrupt JSON: keep defaults, report
        error = "config.json unreadable: %s" % e
    return cfg, error


def save(root, changes):
    """Merge changes into config.json (written whole: a config is small)."""
    path = _join(root, CONFIG_FILE)
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError):
        data = {}
    data.update(changes)
    with open(path, "w") as f:
        json.dump(data, f)


def _merge(cfg, data):
    bad = []
    for k, v in data.items():
        if k not in DEFAULTS:
            bad.append(k)
            continue
        want = type(DEFAULTS[k])
        if want is float and isinstance(v, int):
            v = float(v)
        if type(v) is not want:
            bad.append(k)
            continue
        cfg[k] = v
    return ("config keys ignored: " + ",".join(bad)) if bad else None


def _join(root, name):
    if root in ("", "."):
        return name
    return root.rstrip("/") + "/" + name
