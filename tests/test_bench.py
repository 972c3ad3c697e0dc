"""tests/mp/bench_pipeline.py under MicroPython on a tiny synthetic model and stream: the
output parses and every figure is there and positive. No timing bound is checked."""

from __future__ import annotations

import numpy as np

from codegen.export import export_forest
from hil import bench
from hil.rig import MICROPYTHON
from host import train
from host.firmware import use_firmware
from host.flash import build_image

use_firmware()
from core import featspec  # noqa: E402

PAYLOADS = 400  # 800 raw samples -> 191 feature frames; warm-up, probe and 100 EMG steps


def _tiny_package(out):
    """Two shallow trees on the time-domain features (window 40): the front end the
    bench times is the package's own extractor."""
    rng = np.random.default_rng(7)
    X = rng.integers(0, 5121, size=(200, 32))
    y = (X[:, 0] + X[:, 3] > 5120).astype(int)
    data = train.Frames(X=X, y=y, t_s=np.arange(200) / 50.0, emg_mode=0x03)
    model = train.train_forest(data, n_estimators=2, max_depth=3, seed=0)
    return export_forest(model, out, model_id="bench-tiny", extra_manifest={
        "features": featspec.spec(featspec.TD, 40, 2, 4)})


def test_bench_pipeline_reports_every_figure(tmp_path) -> None:
    assert MICROPYTHON.exists(), f"no MicroPython unix port at {MICROPYTHON}"
    image = build_image("emu", tmp_path / "image")
    pkg = _tiny_package(tmp_path / "package")
    root = bench.stage_package(pkg.dir, tmp_path / "root")
    assert not (root / "package" / "model.py").exists()
    payloads = tmp_path / "payloads.bin"
    rng = np.random.default_rng(1)
    payloads.write_bytes(rng.integers(0, 256, size=PAYLOADS * 16, dtype=np.uint8).tobytes())

    got = bench.run_pipeline(image, root, payloads, "192K", {
        "BENCH_REPEAT": "1", "BENCH_STEPS": "100", "BENCH_WARMUP": "150"}, timeout=120)

    for key in bench.KEYS:
        assert key in got, key
        assert got[key] > 0, (key, got[key])
    for key in bench.ZERO_KEYS:
        assert got[key] >= 0, (key, got[key])
    assert got["button_alloc_events"] == 0  # booted, tared and armed before the probe
    assert got["button_alloc_b_per_step"] == 0  # the control step allocates nothing
    assert got["intent_alloc_b_per_frame"] == 0  # auto shipped the compact forest
    assert got["emg_alloc_frames"] > 0
    assert got["mpy"] == 1  # the compiled image, not firmware/ source
    assert 160 * 1024 < got["heap"] <= 192 * 1024  # usable part of the 192K heap
    assert got["payloads"] == PAYLOADS
    assert got["frames"] == (2 * PAYLOADS - 40) // 4 + 1
    assert got["button_steps"] == 100 and got["emg_steps"] == 100
    assert 0 <= got["opens"] <= got["frames"]
    assert got["features"] == 32


def test_parse_ignores_other_lines() -> None:
    assert bench.parse("MODEL loaded x\na=1\nb=2.5\nnot a line=3\n") == {"a": 1.0, "b": 2.5}
