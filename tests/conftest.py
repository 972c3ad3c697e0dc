"""Shared fixtures: one firmware image and one trained model package per test session."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from codegen.export import export_forest
from hil import demo
from hil.plant import PlantParams
from host import train
from host.flash import build_image, install_emulated

SESSION = "12345-1"


@pytest.fixture(scope="session")
def image(tmp_path_factory) -> Path:
    return build_image("emu", tmp_path_factory.mktemp("image") / "img")


@pytest.fixture(scope="session")
def split() -> demo.Split:
    return demo.split_session(demo.DATA / SESSION)


@pytest.fixture(scope="session")
def package(tmp_path_factory, split) -> Path:
    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    out = tmp_path_factory.mktemp("package")
    return export_forest(model, out, model_id="test", extra_manifest=demo.manifest_extra()).dir


@pytest.fixture
def make_flash(tmp_path, image, package):
    """make_flash(mode=..., package=True|False|Path, **config) -> flash folder."""
    def make(mode: str = "button", with_package: bool | Path = True, **cfg) -> Path:
        conf = demo.device_config(PlantParams(), stroke_mm=20.0)
        conf.update(mode=mode, **cfg)
        pkg = package if with_package is True else (with_package or None)
        flash = tmp_path / "flash"
        if flash.exists():
            shutil.rmtree(flash)
        return install_emulated(image, flash, pkg, conf)
    return make
