"""The esp32 profile (classic ESP32, no PSRAM, 96 KiB MicroPython heap) end to end in HIL:
a compact-backend model loads, the Myo link streams, and the live heap stays in budget."""

from __future__ import annotations

import pytest

from codegen.export import export_forest
from core import profiles
from hil import demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import train
from host.flash import install_emulated


@pytest.fixture(scope="module")
def esp32_package(tmp_path_factory, split):
    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    out = tmp_path_factory.mktemp("esp32-package")
    return export_forest(model, out, model_id="esp32", extra_manifest=demo.manifest_extra(),
                         profile="esp32")


def test_esp32_boots_with_compact_model_within_heap(tmp_path, image, split, esp32_package):
    assert esp32_package.manifest["backend"] == "compact"
    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    flash = install_emulated(image, tmp_path / "flash", esp32_package.dir, conf)
    rec = split.test
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    rig = Rig(flash, Plant(PlantParams(), seed=4), replay, profile="esp32")
    rig.effort = demo._effort_from(rec, replay)
    res = rig.run(demo.BOOT_TO_STREAM_S + 10.0)
    assert not any("MemoryError" in ln or "memory allocation failed" in ln
                   for ln in res.console), res.console[:10]
    assert res.lines(" MODEL loaded "), res.console[:10]
    assert len(res.telemetry) > 0
    budget = profiles.PROFILES["esp32"]["heap"]
    assert res.heap_peak is not None and 0 < res.heap_peak <= budget
    assert res.heap_hw is not None and res.heap_hw <= budget
