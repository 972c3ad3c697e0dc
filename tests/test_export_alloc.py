"""The package the tools ship by default allocates nothing per frame (issue 12: "no
allocation on the per-frame path including the classifier").

`orthosis train`, make flash, make replay and make demo export the demo's forest (10 trees,
depth 8) for the esp32s3 with backend "auto". m2cgen fits that profile, but its score()
builds lists and floats every frame (about 1-2 KB), so garbage collection would fall inside
control steps; auto ships the compact forest. Measured in the device's MicroPython (the
32-bit frozen build): the package loaded by core.modelpkg and stepped through core.intent
with the heap locked (tests/mp/package_alloc.py). m2cgen still ships when asked for, with
its per-frame allocation in the manifest."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codegen import unixport
from codegen.export import export_forest
from codegen.measure import _rows_text, unix_march
from hil import demo
from host import train
from host.firmware import use_firmware
from host.flash import build_image, plant_package

use_firmware()
from core import forest, profiles  # noqa: E402

SCRIPT = Path(__file__).resolve().parent / "mp" / "package_alloc.py"
PROFILE = "esp32s3"  # the tools' default board
FRAMES = 300


@pytest.fixture(scope="module")
def default_model(split):
    """The forest make flash / make replay / make demo train: 10 trees, depth 8, seed 0."""
    return train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)


@pytest.fixture(scope="module")
def frames(split) -> np.ndarray:
    return train.frames(split.test).X[:FRAMES]


def _export(model, out: Path, **kw):
    return export_forest(model, out, model_id="alloc", extra_manifest=demo.manifest_extra(),
                         profile=PROFILE, **kw)


def _run_on_device(pkg, X: np.ndarray, work: Path) -> dict[str, str]:
    """tests/mp/package_alloc.py in the device's MicroPython at the profile's heap, on a
    flash root holding what the package flashes, signed with that root's device key."""
    interp = unixport.select()
    image = build_image("emu", work / "image", march=unix_march(interp), frozen=interp.frozen)
    root = work / "root"
    root.mkdir(parents=True)
    plant_package(root, pkg.dir)
    (work / "frames.txt").write_text(_rows_text(X))
    env = dict(os.environ, MICROPYPATH=os.pathsep.join([str(image.resolve()), ".frozen"]))
    heap = f"{profiles.PROFILES[PROFILE]['heap'] // 1024}K"
    proc = subprocess.run([str(interp.path), "-X", f"heapsize={heap}", str(SCRIPT), str(root),
                           str(work / "frames.txt")], cwd=work, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return dict(line.split("=", 1) for line in proc.stdout.splitlines() if "=" in line)


def test_default_package_allocates_nothing_per_frame(default_model, frames, tmp_path) -> None:
    pkg = _export(default_model, tmp_path / "pkg")  # backend "auto", as the tools call it
    assert pkg.backend == "compact"
    assert pkg.manifest["budget"]["alloc_per_frame"] == 0
    got = _run_on_device(pkg, frames, tmp_path / "dev")
    assert got["backend"] == "compact" and int(got["frames"]) == len(frames)
    assert got["locked"] == "ok", got["locked"]  # every frame stepped with the heap locked
    assert int(got["alloc_b_per_frame"]) == 0
    # the device's p_open is core.forest's integer permille, as the host computes it
    p_open = forest.load(str(pkg.entry)).permille_of(pkg.manifest["open_index"])
    assert [int(v) for v in got["p_open"].split(",")] == [p_open(x) for x in frames.tolist()]


def test_m2cgen_ships_only_when_asked_and_reports_its_allocation(default_model, frames,
                                                                tmp_path) -> None:
    pkg = _export(default_model, tmp_path / "pkg", backend="m2cgen")
    assert pkg.backend == "m2cgen"
    per_frame = pkg.manifest["budget"]["alloc_per_frame"]
    assert per_frame > 1000  # lists and floats per tree, every frame
    got = _run_on_device(pkg, frames[:20], tmp_path / "dev")
    assert got["backend"] == "m2cgen"
    assert got["locked"].startswith("MemoryError")  # what the heap lock proves it does
    assert int(got["alloc_b_per_frame"]) > 1000
