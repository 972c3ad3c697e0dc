"""core.donning: the channel map, the estimate of a rotation and of gains from the
calibration's means, the device's own cue procedure, and the app running it at boot on a
fake board. Runs under CPython and MicroPython."""
import os

from fakeboard import FakeBoard, cfg, fresh, raises

from core import donning, donning_run
from core.app import App
from core.donning import GAIN_ONE, ChannelMap
from core.donning_run import Procedure

_cfg = cfg
_fresh = fresh


def test_map_shifts_channels_and_scales_with_rounding_half_away_from_zero():
    m = ChannelMap(1, [256, 512, 128, 256, 256, 256, 256, 64])
    x = [10, 20, -3, 3, 4, 5, 6, 7]
    out = list(m.apply(x))
    # out[c] = g_c * x[c + 1]: 20, -3 * 2, 3 / 2 = 1.5 -> 2, 4, 5, 6, 7, 10 / 4 = 2.5 -> 3
    assert out == [20, -6, 2, 4, 5, 6, 7, 3]
    assert list(ChannelMap(0, [128] * 8).apply([-3, 3, -1, 1, 0, 2, -2, 5])) == \
        [-2, 2, -1, 1, 0, 1, -1, 3]
    ident = ChannelMap()
    assert ident.identity and ident.apply(x) is x
    assert list(ChannelMap(0, [1024] * 8).apply([32000] * 8)) == [65535] * 8  # clamped
    assert list(ChannelMap(1, [256] * 8).apply([60000 + c for c in range(8)])) == [
        60000 + (c + 1) % 8 for c in range(8)]  # mode 0x01's values keep their range
    raises(ValueError, ChannelMap, 8)
    raises(ValueError, ChannelMap, 0, [256] * 7)
    raises(ValueError, ChannelMap, 0, [2000] * 8)


def _means(open_, close, rest=None, scale=1):
    rest = rest or [20] * 8
    return [[v * scale for v in rest], [v * scale for v in open_],
            [v * scale for v in close]]


OPEN = [400, 300, 60, 40, 30, 80, 100, 200]
CLOSE = [60, 150, 120, 50, 250, 200, 260, 240]


def _roll(v, k):
    return [v[(c - k) % 8] for c in range(8)]  # what electrode c saw, c + k sees


def test_estimate_finds_the_rotation_of_a_rotated_band():
    ref = _means(OPEN, CLOSE)
    for k in range(8):
        new = _means(_roll(OPEN, k), _roll(CLOSE, k))
        m = donning_run.estimate(ref, new, "none")
        assert m.shift == k, (k, m.shift)
        # mapped, the new donning's samples line up with the reference's electrodes
        assert list(m.apply(_roll(OPEN, k))) == OPEN
    assert donning_run.estimate(ref, ref, "channel").identity


def test_estimate_gains_per_channel_and_global():
    ref = _means(OPEN, CLOSE)
    twice = _means(OPEN, CLOSE, scale=2)  # every electrode reads twice as much
    assert list(donning_run.estimate(ref, twice, "channel").gains) == [128] * 8
    assert list(donning_run.estimate(ref, twice, "global").gains) == [128] * 8
    weak = _means(OPEN[:7] + [50], CLOSE[:7] + [60])  # electrode 7 reads a quarter
    g = list(donning_run.estimate(ref, weak, "channel", rotate=False).gains)
    assert g[7] == 1024 and g[:7] == [GAIN_ONE] * 7  # (200 + 240) / (50 + 60) = 4
    dead = _means(OPEN[:7] + [0], CLOSE[:7] + [0], rest=[20] * 7 + [0])
    assert donning_run.estimate(ref, dead, "channel", rotate=False).gains[7] == 1024  # clamped
    no_close = [ref[0], ref[1], None]
    assert donning_run.estimate(no_close, no_close).identity  # open alone is enough
    raises(ValueError, donning_run.estimate, ref, [ref[0], None, ref[2]])
    raises(ValueError, donning_run.estimate, ref, ref, "sometimes")


def test_procedure_cues_and_measures_each_phase_after_the_reaction():
    p = Procedure()
    x = [1, -2, 3, -4, 5, -6, 7, -8]
    cues = []
    k = 0
    while not p.feed(x, k * 5000):  # 200 Hz
        c = p.take_cue()
        if c >= 0:
            cues.append((k, c))
        k += 1
    assert k == 2400  # 3 + 3 + 2 + 3 + 1 s
    assert cues == [(0, donning.REST), (600, donning.OPEN), (1200, donning.REST),
                    (1600, donning.CLOSE), (2200, donning.REST)]
    # each phase less its first 0.5 s: rest 2.5 + 1.5 + 0.5 s, open 2.5 s, close 2.5 s
    assert list(p.stats.counts) == [900, 500, 500]
    assert p.stats.means()[donning.OPEN] == [16 * abs(v) for v in x]


def test_at_boot_uses_the_stored_map_of_this_model_only():
    cfg = {"donning_at_boot": False, "donning_model": "m1", "donning_shift": 2,
           "donning_gains": [300] * 8}
    m, run, text = donning.at_boot(cfg, {"model_id": "m1"})
    assert m.shift == 2 and run is None and "shift 2" in text
    m, run, _ = donning.at_boot(cfg, {"model_id": "m2"})
    assert m is None and run is None  # measured against another model's reference
    cfg["donning_at_boot"] = True
    m, run, text = donning.at_boot(cfg, {"model_id": "m2"})
    assert run is None and "no reference" in text
    ref = _means(OPEN, CLOSE)
    m, run, _ = donning.at_boot(cfg, {"model_id": "m2", "donning_reference": ref,
                                      "donning": {"gains": "global", "rotate": True}})
    assert run is not None and run.gain_mode == "global"


def test_config_schema_checks_the_stored_map():
    """The map config.json carries is checked like every other key (core.schema): a
    shift past the 8 electrodes, gains outside 1/4..4 or not one per channel are refused."""
    from core import config

    c = dict(config.DEFAULTS)
    for bad in ({"donning_shift": 8}, {"donning_shift": -1}, {"donning_gains": [256] * 7},
                {"donning_gains": [256] * 7 + [2000]}, {"donning_gains": [256.0] * 8},
                {"donning_model": "x" * 200}, {"donning_at_boot": 1}):
        assert config.merge(c, bad), bad
    assert c == config.DEFAULTS
    ok = {"donning_shift": 7, "donning_gains": [64] * 4 + [1024] * 4, "donning_model": "m",
          "donning_at_boot": True}
    assert config.merge(c, ok) is None and c["donning_gains"][7] == 1024
    assert config.merge(c, {"donning_gains": []}) is None  # no gains: all 256


def _constant_forest_package(root, reference, device_id):
    """A one-leaf compact forest on the time-domain features (p_open 0 always), with a
    donning reference, signed with the device's key (provisioned here) for this device:
    enough to boot EMG control and calibrate against."""
    import hashlib
    import json

    from forest_cases import _write

    from core import featspec, link, modelpkg

    try:
        os.mkdir(root + "/package")
    except OSError:
        pass
    _write(root + "/package/forest.bin", [("leaf", 0)], 32)
    with open(root + "/package/forest.bin", "rb") as f:
        blob = f.read()
    manifest = {"format": 2, "model_id": "tiny", "backend": "compact", "classes": [0, 1],
                "open_index": 1, "n_features": 32, "features": featspec.spec("td", 24, 2, 4),
                "l_open": 600, "l_close": 600, "median_window_s": 0.5,
                "donning_reference": reference, "donning": {"gains": "channel",
                                                            "rotate": True},
                "package_counter": 1, "device_id": device_id,
                "files": {"forest.bin": {"bytes": len(blob),
                                         "sha256": hashlib.sha256(blob).digest().hex()}}}
    raw = json.dumps(manifest).encode()
    a = link.Auth(root)
    a.provision(bytes(range(32)))
    with open(root + "/package/manifest.json", "wb") as f:
        f.write(raw)
    with open(root + "/package/manifest.sig", "w") as f:
        f.write(modelpkg.signature(a.hmac, raw))


def test_donning_at_boot_cues_measures_and_maps_before_the_features():
    from core import config, donning

    open_pat = [40, 30, 6, 4, 3, 8, 10, 20]
    close_pat = [6, 15, 12, 5, 25, 20, 26, 24]
    ref = [[32] * 8, [16 * v for v in open_pat], [16 * v for v in close_pat]]
    b = FakeBoard(_fresh("donning"))
    _constant_forest_package(b.ROOT, ref, b.DEVICE_ID.hex())
    config.save(b.ROOT, {"stroke_mm": 20.0, "loadcell_counts_per_n": 21894.0})  # calibrated
    app = App(b, _cfg(mode="emg", donning_at_boot=True))
    assert app.intent is not None and app.donning is not None
    assert app.envelope.n_features == 32  # the package's spec built the extractor
    # the band sits 2 electrodes round: electrode c + 2 reads what the training's c read
    x = [0] * 8
    k = 0
    while app.donning is not None:
        t = k * 5000
        ms = t // 1000
        pat = open_pat if 3000 <= ms < 6000 else (close_pat if 8000 <= ms < 11000 else None)
        for c in range(8):
            v = pat[(c - 2) % 8] if pat else 2
            x[c] = v if k % 2 else -v
        app._sample(x, t)
        k += 1
        assert app.intent.filter._count == 0  # no control while it calibrates
        if k % 200 == 0:
            b.tx = []  # telemetry of every frame; nobody reads it here
    assert k == 2401
    app.log.flush()  # the event log queues lines in RAM; the run loop writes them
    assert [ln.split("DONNING ")[1] for ln in b.logged("DONNING")][:4] == [
        "calibrating: rest, open, rest, close", "rest", "open", "rest"]
    assert app.cmap.shift == 2
    assert list(app.cmap.gains) == [256] * 8  # the same amplitudes as the reference
    saved, err = config.load(b.ROOT)
    assert err is None, err
    assert saved["donning_shift"] == 2 and saved["donning_model"] == "tiny"
    assert saved["donning_at_boot"] is False  # one-shot
    # the next boot uses the stored map without calibrating again
    app2 = App(b, saved)
    assert app2.donning is None and app2.cmap.shift == 2
    assert isinstance(app2.cmap, donning.ChannelMap)
    for _ in range(24):
        app2._sample(x, 0)
    assert app2.frames == 1  # frames flow through map and features into the model
