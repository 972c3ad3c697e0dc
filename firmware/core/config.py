"""Device configuration: a schema of defaults and allowed ranges, and config.json.

config.json holds what calibration and the clinic set for this device (stroke, load cell
scale, overrides). The model package's thresholds and filter window, when it carries them,
win over both: they were chosen with the model.

Every value is checked against the schema (core.schema: the ranges beside these
defaults), on the device (at boot and in CONFIG_SET) and on the host (before it sends),
from that one table. A config.json that is missing,
unreadable, lacks a calibration key (schema.REQUIRED) or holds a value of the wrong type or out
of range is not replaced by defaults: the device boots with a latched CONFIG fault and
never actuates until the clinic writes a valid one and the device restarts. Writes are
atomic (core.atomic): a cut mid-write leaves the previous file.
"""
import json

from core import atomic

DEFAULTS = {
    "mode": "emg",  # "emg" | "button" | "host" | "monitor" (core.app)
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
    "loadcell_counts_per_n": 21894.0,  # calibrated per device (required in config.json)
    "loadcell_timeout_ms": 60,
    "loadcell_stuck_reads": 12,  # this many identical raw conversions: the ADC is stuck
    "follow_n": 1.0,  # a retraction to the full stroke raises the force by this, or the
    # load cell is not measuring
    "tare_samples": 8,
    "emg_timeout_ms": 100,
    "emg_settle_ms": 500,
    "stall_ms": 300,
    "stall_duty": 400,
    "stall_speed_mm_s": 0.5,
    "stall_error_mm": 1.0,
    "encoder_wrong_mm": 1.0,  # moved this far against the motor's command: encoder fault
    "fault_clear_ms": 500,
    "release_duty": 800,  # permille, open loop, towards extension
    "release_ms": 3000,  # longest release drive (covers the whole travel at release_duty)
    "release_confirm_ms": 200,  # slack and home for this long: released
    "slack_n": 3.0,  # tendon force below this: slack, the hand is free to close
    "button_max_ms": 60000,  # a press held longer is a stuck button
    "host_lease_ms": 3000,  # host-commanded targets expire without a fresh message
    "watchdog_ms": 1000,  # hardware watchdog timeout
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
    """Returns (cfg, error). error is None, or a short text: the config is unusable and
    the device must not actuate (cfg then holds the defaults, for the parts that only
    report). Unknown keys are ignored and named in `ignored`."""
    cfg = dict(DEFAULTS)
    try:
        with open(_join(root, CONFIG_FILE)) as f:
            data = json.load(f)
    except OSError:
        return cfg, "no config.json: not configured"
    except Exception as e:  # corrupt JSON, a torn write that escaped the rename
        return cfg, "config.json unreadable: %s" % e
    if not isinstance(data, dict):
        return cfg, "config.json is not an object"
    return cfg, merge(cfg, data, True, required=True)


def merge(cfg, changes, skip_unknown=False, required=False):
    """Check `changes` against the schema (core.schema), then apply them to cfg. Returns
    None, or the first error (cfg untouched then). The schema is loaded for the check and
    dropped after it: its table is only needed at boot and when the host writes."""
    import sys

    fresh = "core.schema" not in sys.modules
    from core import schema, unload

    err = schema.missing(changes) if required else None
    if err is None:
        err = schema.merge(cfg, changes, skip_unknown)
    if fresh:
        unload("core.schema")
    return err


def save(root, changes):
    """Merge checked changes into config.json, atomically (the file is small: written
    whole). Raises ValueError on a bad change, OSError when the flash refuses."""
    path = _join(root, CONFIG_FILE)
    try:
        with open(path) as f:
            data = json.load(f)
        if not isinstance(data, dict):
            data = {}
    except (OSError, ValueError):
        data = {}
    cfg = dict(DEFAULTS)
    merge(cfg, data, True)
    err = merge(cfg, changes)
    if err:
        raise ValueError(err)
    for k in changes:
        data[k] = cfg[k]
    atomic.write(path, json.dumps(data).encode())


def _join(root, name):
    if root in ("", "."):
        return name
    return root.rstrip("/") + "/" + name
