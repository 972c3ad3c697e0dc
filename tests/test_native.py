"""The native backend: m2cgen's C as a MicroPython native module for the emulator's 32-bit
build (x86), checked against scikit-learn on every frame; the device refuses native code
for another architecture."""

from __future__ import annotations

import json

import numpy as np
import pytest

from codegen import unixport
from codegen.export import export_forest
from codegen.measure import m2cgen_loader, predict
from hil import demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import package as hpackage
from host import train
from host.flash import install_emulated, plant_package

pytestmark = pytest.mark.skipif(unixport.select().bits != 32,
                                reason="the native module targets the 32-bit (x86) build")


@pytest.fixture(scope="module")
def native_pkg(tmp_path_factory, split):
    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    out = tmp_path_factory.mktemp("native")
    pkg = export_forest(model, out, model_id="native", extra_manifest=demo.manifest_extra(),
                        backend="native", verify_X=train.frames(split.test).X)
    return model, pkg


def test_native_module_is_sklearn_on_every_frame(native_pkg, split) -> None:
    model, pkg = native_pkg
    m = pkg.manifest
    assert m["backend"] == "native" and m["native"]["arch"] == unixport.MARCH
    assert m["verified"]["decision_mismatches"] == 0 and m["verified"]["max_abs_error"] <= 1e-6
    assert m["verified"]["rows"] == len(train.frames(split.test).X)
    mpy = pkg.dir / "model.mpy"
    assert mpy.read_bytes()[:1] == b"M" and (pkg.dir / "model.mpy.src" / "model.c").is_file()
    X = split.train.X[:500]
    P = predict(m2cgen_loader(mpy), X, "2M")
    np.testing.assert_allclose(P, model.predict_proba(X), rtol=0, atol=1e-6)
    b = m["budget"]
    assert b["fits"] and b["alloc_per_call"] <= 64  # score(): two floats and a list


def _boot(tmp_path, image, split, pkg_dir, plant=False):
    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    conf.update(mode="emg")
    flash = install_emulated(image, tmp_path / "flash", None if plant else pkg_dir, conf)
    if plant:
        plant_package(flash, pkg_dir)
    rec = split.test
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    rig = Rig(flash, Plant(PlantParams(), seed=4), replay)
    rig.effort = demo._effort_from(rec, replay)
    return rig.run(demo.BOOT_TO_STREAM_S + 6.0)


def test_device_runs_the_native_model(native_pkg, tmp_path, image, split) -> None:
    res = _boot(tmp_path, image, split, native_pkg[1].dir)
    assert res.lines(" MODEL loaded native"), res.console[:8]
    assert len(res.telemetry) > 100 and res.telemetry["p_open"].max() > 0


def test_device_refuses_native_code_for_another_cpu(native_pkg, tmp_path, image, split) -> None:
    src = native_pkg[1].dir
    pkg = tmp_path / "xtensa"
    pkg.mkdir()
    for name in ("model.mpy", "manifest.json"):
        (pkg / name).write_bytes((src / name).read_bytes())
    m = json.loads((pkg / "manifest.json").read_text())
    m["native"]["arch"] = "xtensawin"
    (pkg / "manifest.json").write_text(json.dumps(m))
    hpackage.seal(pkg)  # built here (for another board): the host signs it, the device refuses
    res = _boot(tmp_path, image, split, pkg, plant=True)
    assert res.lines("model refused: model is native code for 'xtensawin', this device runs "
                     "'x86'"), res.console[:8]
    assert res.trace["duty"].max() <= 0  # button-only, and nobody pressed it
