"""core.schema edge by edge, under CPython and MicroPython: every range as reviewed (the
table below is the reviewed copy: a change to an allowed range must be made in both
places, on purpose), each bound accepted and the nearest value past it refused; the
cross checks at their exact limits; keys without a range."""
from core import config, schema

# (lo, hi) for numbers, the allowed values otherwise: the hardware's limits (80 N motor,
# 25 mm travel, 80 Hz HX711), the PID's 50..200 Hz, and what keeps docs/safety.md's bounds
# finite
REVIEWED = {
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
    "donning_shift": (0, 7),  # issue 10: the 8 electrodes round the forearm
}


def _ok(k, v):
    return schema._check(k, v)[1] is None


def test_every_range_is_the_reviewed_one_edge_by_edge():
    assert sorted(schema.RANGES) == sorted(REVIEWED)
    for k in sorted(REVIEWED):
        r = REVIEWED[k]
        if isinstance(r[0], str) or k == "emg_mode":
            for v in r:
                assert _ok(k, v), (k, v)
            assert not _ok(k, "turbo" if isinstance(r[0], str) else 2), k
            continue
        lo, hi = r
        step = 1 if type(config.DEFAULTS[k]) is int else 0.01
        assert _ok(k, lo) and _ok(k, hi), (k, lo, hi)
        assert not _ok(k, lo - step) and not _ok(k, hi + step), (k, lo, hi)


def test_cross_checks_at_their_exact_limits():
    c = dict(config.DEFAULTS)
    # the calibration's stall force must stay below the soft limit, at it too
    assert config.merge(dict(c), {"calib_force_n": 45.0, "force_soft_n": 40.0}) == \
        "calib_force_n must be below force_soft_n"
    assert config.merge(dict(c), {"calib_force_n": 40.0, "force_soft_n": 40.0}) == \
        "calib_force_n must be below force_soft_n"
    assert config.merge(dict(c), {"calib_force_n": 39.5, "force_soft_n": 40.0}) is None
    # at 50 Hz a period is 20 ms: the load cell's timeout at least 2 x 20 + 15 = 55 ms,
    # the EMG's at least 70 + 20 = 90 ms
    for k, least in (("loadcell_timeout_ms", 55), ("emg_timeout_ms", 90)):
        assert config.merge(dict(c), {"control_hz": 50, k: least}) is None, k
        assert config.merge(dict(c), {"control_hz": 50, k: least - 1}), k
    # at 200 Hz, 5 ms: 25 ms is below the load cell's range anyway, 75 below the EMG's
    assert config.merge(dict(c), {"control_hz": 200, "loadcell_timeout_ms": 35}) is None
    # the period is whole milliseconds, rounded down: at 77 Hz 12 ms (12.99), so 39 ms
    for ms, ok in ((39, True), (38, False)):
        err = config.merge(dict(c), {"control_hz": 77, "watchdog_ms": 400,
                                     "loadcell_timeout_ms": ms})
        assert (err is None) == ok, (ms, err)
    # the tendon's slack threshold must stay below the soft limit, at it too
    for slack, soft in ((12.0, 10.0), (10.0, 10.0)):
        assert config.merge(dict(c), {"slack_n": slack, "force_soft_n": soft,
                                      "calib_force_n": 5.0}) == \
            "slack_n must be below force_soft_n", (slack, soft)
    assert config.merge(dict(c), {"slack_n": 9.5, "force_soft_n": 10.0,
                                  "calib_force_n": 5.0}) is None


def test_keys_without_a_range_need_only_their_type():
    c = dict(config.DEFAULTS)
    for k, v in (("actuate", True), ("actuate", False), ("home_at_boot", True),
                 ("calibrate_at_boot", True), ("stream_raw", True),
                 ("myo_address", ""), ("myo_address", "a0B1c2D3e4F5")):
        assert config.merge(dict(c), {k: v}) is None, (k, v)
    for v in ("a0b1c2d3e4f", "a0b1c2d3e4f5a", "a0b1c2d3e4fg"):
        assert config.merge(dict(c), {"myo_address": v}) == \
            "myo_address: must be 12 hex digits or empty", v
    assert config.merge(dict(c), {"actuate": 1}) == "actuate: must be bool"
