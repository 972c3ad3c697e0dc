"""The configuration schema: the allowed range of every key of core.config.DEFAULTS, and
the checks between keys. Imported only to validate (at boot and when the host writes a
change) and unloaded after: the table costs RAM the control loop does not need.
"""
from core.config import DEFAULTS

# (lo, hi) for numbers; a tuple of allowed values for strings. Limits come from the
# hardware (80 N motor, 25 mm travel, 80 Hz HX711), the control design (the PID is tuned
# for 50..200 Hz) and what keeps every bound in docs/safety.md finite.
RANGES: dict = {
    "mode": ("emg", "button", "host", "monitor"),
    "emg_mode": (1, 3),
    "envelope_window": (4, 255),
    "median_window_s": (0.1, 2.0),
    "l_open": (0, 1000),
    "l_close": (0, 1000),
    "control_hz": (50, 200),
    "stroke_mm": (5.0, 25.0),
    "calib_force_n": (5.0, 50.0),
    "calib_max_mm": (5.0, 25.0),
    "calib_duty": (200, 800),
    "kp": (0.0, 5000.0),
    "ki": (0.0, 20000.0),
    "kd": (0.0, 200.0),
    "force_soft_n": (5.0, 75.0),
    "force_hard_n": (10.0, 78.0),
    "force_min_n": (-50.0, -1.0),
    "loadcell_counts_per_n": (2000.0, 200000.0),
    "loadcell_timeout_ms": (35, 500),
    "loadcell_stuck_reads": (4, 80),
    "follow_n": (0.2, 10.0),
    "tare_samples": (4, 64),
    "emg_timeout_ms": (80, 1000),
    "emg_settle_ms": (100, 5000),
    "stall_ms": (50, 2000),
    "stall_duty": (100, 1000),
    "stall_speed_mm_s": (0.1, 5.0),
    "stall_error_mm": (0.2, 5.0),
    "encoder_wrong_mm": (0.2, 5.0),
    "fault_clear_ms": (100, 10000),
    "release_duty": (300, 1000),
    "release_ms": (1000, 10000),
    "release_confirm_ms": (50, 2000),
    "slack_n": (0.5, 15.0),
    "button_max_ms": (2000, 600000),
    "host_lease_ms": (500, 60000),
    "watchdog_ms": (200, 8000),
    "log_max_bytes": (4096, 1048576),
    "home_duty": (200, 1000),
    "home_still_ms": (50, 2000),
    "home_timeout_ms": (1000, 20000),
    "donning_shift": (0, 7),  # electrodes round the forearm (core.donning)
}
DONNING_GAIN = (64, 1024)  # 1/256: 1/4..4, core.donning.GAIN_MIN..GAIN_MAX
MODEL_ID_MAX = 128  # the package model ids host.cli and hil.demo make are shorter

REQUIRED = ("stroke_mm", "loadcell_counts_per_n")  # per device: never a nominal value


def missing(data):
    for k in REQUIRED:
        if k not in data:
            return "config.json lacks %s" % k
    return None


def merge(cfg, changes, skip_unknown=False):
    """Check `changes`, then apply them to cfg. Returns None, or the first error (cfg
    untouched then)."""
    trial = dict(cfg)
    for k in changes:
        if k not in DEFAULTS:
            if skip_unknown:
                continue
            return "%s: unknown key" % k
        v, err = _check(k, changes[k])
        if err:
            return "%s: %s" % (k, err)
        trial[k] = v
    err = cross_check(trial)
    if err:
        return err
    for k in trial:
        cfg[k] = trial[k]
    return None


def cross_check(cfg):
    """Constraints between keys."""
    if cfg["force_soft_n"] >= cfg["force_hard_n"]:
        return "force_soft_n must be below force_hard_n"
    if cfg["calib_force_n"] >= cfg["force_soft_n"]:
        return "calib_force_n must be below force_soft_n"
    if cfg["slack_n"] >= cfg["force_soft_n"]:
        return "slack_n must be below force_soft_n"
    if cfg["watchdog_ms"] * cfg["control_hz"] < 20000:
        return "watchdog_ms must span at least 20 control periods"
    period_ms = 1000 // cfg["control_hz"]
    # a timeout shorter than the data it watches faults in normal wear: the HX711 converts
    # every 12.5 ms and is read once a period; EMG frames come every 20 ms, in bursts up
    # to a BLE connection interval (50 ms) apart
    if cfg["loadcell_timeout_ms"] < 2 * period_ms + 15:
        return "loadcell_timeout_ms must be at least two control periods and 15 ms"
    if cfg["emg_timeout_ms"] < 70 + period_ms:
        return "emg_timeout_ms must be at least 70 ms and a control period"
    if cfg["release_confirm_ms"] >= cfg["release_ms"]:
        return "release_confirm_ms must be shorter than release_ms"
    return None


def _check(k, v):
    want = type(DEFAULTS[k])
    if want is float and type(v) is int:
        v = float(v)
    if type(v) is not want:
        return v, "must be %s" % want.__name__
    r = RANGES.get(k)
    if r is None:
        if k == "myo_address" and v and (len(str(v)) != 12 or not _hex(str(v))):
            return v, "must be 12 hex digits or empty"
        if k == "donning_gains" and isinstance(v, list) and v:
            lo, hi = DONNING_GAIN
            if len(v) != 8 or any(type(g) is not int or not lo <= g <= hi for g in v):
                return v, "must be empty or 8 integers within %d..%d" % DONNING_GAIN
        if k == "donning_model" and isinstance(v, str) and len(v) > MODEL_ID_MAX:
            return v, "must be at most %d characters" % MODEL_ID_MAX
        return v, None
    if want is str or k == "emg_mode":
        if v not in r:
            return v, "must be one of %s" % (r,)
    elif not (r[0] <= v <= r[1]):  # also refuses NaN
        return v, "must be within %s..%s" % r
    return v, None


def _hex(text):
    for c in text:
        if c not in "0123456789abcdefABCDEF":
            return False
    return True
