"""Backends, budgets and the package: compact forest under MicroPython (viper and bytecode)
and the C backend against scikit-learn on every training and test frame; which backend
each profile ships; refusals that name the numbers; the manifest's provenance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from codegen import budget, c_backend, compact
from codegen.errors import CodegenError
from codegen.export import (
    data_hash,
    export_forest,
    float32_decision_mismatches,
    generate_source,
    m2cgen_proba,
    verify_on_device,
)
from codegen.measure import compact_loader, m2cgen_loader, measure_ram, predict
from codegen.mpy import compile_mpy
from core import profiles
from hil import demo
from host import train

FRAMES_HEAP = "4M"  # exactness runs: the rows file, not the model, needs the room


@pytest.fixture(scope="module")
def frames(split) -> np.ndarray:
    """Every training and test frame of the demo session."""
    return np.concatenate([split.train.X, train.frames(split.test).X])


@pytest.fixture(scope="module", params=[(10, 8), (30, 8), (10, None)],
                ids=["10x8", "30x8", "10xfull"])
def model(request, split) -> RandomForestClassifier:
    trees, depth = request.param
    return train.train_forest(split.train, n_estimators=trees, max_depth=depth, seed=0)


def _assert_like_sklearn(model: RandomForestClassifier, P: np.ndarray, X: np.ndarray) -> None:
    np.testing.assert_allclose(P, model.predict_proba(X), rtol=0, atol=1e-6)
    decided = model.classes_[np.argmax(P, axis=1)]  # argmax: classes_[0] wins a tie, as sklearn
    bad = np.flatnonzero(decided != model.predict(X))
    assert bad.size == 0, f"rows {bad[:10]} decide differently"


def test_compact_exact_under_micropython(model, frames, tmp_path: Path) -> None:
    cf = compact.from_sklearn(model)
    path = tmp_path / "forest.bin"
    path.write_bytes(compact.to_bytes(cf))
    host = compact.predict_proba(cf, frames)
    for fast in (True, False):
        P = predict(compact_loader(path, fast=fast), frames, FRAMES_HEAP, timeout=300)
        assert np.array_equal(P, host), f"fast={fast}: device and host walk differ"
        _assert_like_sklearn(model, P, frames)
    r = compact.check_exact(model, cf, frames)  # and in single precision, as on the ESP32
    assert r["ok"] and r["float32_decision_mismatches"] == 0, r


def test_compact_keeps_sklearn_ties(tmp_path: Path) -> None:
    """Two unpruned trees on noisy labels: many rows at exactly [0.5, 0.5], class 0 wins."""
    rng = np.random.default_rng(4)
    X = rng.integers(0, 256, size=(1500, 8))
    y = ((X[:, 0] + X[:, 1] > 256) ^ (rng.random(1500) < 0.4)).astype(int)
    model = RandomForestClassifier(n_estimators=2, random_state=0).fit(X[:800], y[:800])
    cf = compact.from_sklearn(model)
    path = tmp_path / "forest.bin"
    path.write_bytes(compact.to_bytes(cf))
    P = predict(compact_loader(path), X, FRAMES_HEAP)
    _assert_like_sklearn(model, P, X)
    assert np.sum(P[:, 0] == P[:, 1]) > 50


def test_c_backend_exact(model, frames, tmp_path: Path) -> None:
    assert {"-std=c99", "-Wall", "-Werror"} <= set(c_backend.CFLAGS)
    src, cm = c_backend.build(model, tmp_path)
    assert src.read_text().count("void score(double * input, double * output)") == 1
    _assert_like_sklearn(model, cm.predict_proba(frames), frames)


def test_c_backend_warnings_are_errors(tmp_path: Path) -> None:
    src = tmp_path / "bad.c"
    src.write_text("int f(void) { int unused; return 0; }\n")
    with pytest.raises(CodegenError, match="unused"):
        c_backend.compile_shared(src, tmp_path / "bad.so")


def test_device_check_catches_a_wrong_forest(tmp_path: Path, split, frames) -> None:
    model = train.train_forest(split.train, n_estimators=3, max_depth=4, seed=0)
    cf = compact.from_sklearn(model)
    leaves = cf.leaves.copy()
    leaf = int(np.flatnonzero(leaves < compact.fw.SCALE)[0])
    leaves[leaf] ^= 1 << 19  # one leaf off by half a vote
    path = tmp_path / "forest.bin"
    path.write_bytes(compact.to_bytes(compact.CompactForest(8, cf.roots, cf.nodes, leaves)))
    with pytest.raises(CodegenError, match="differs"):
        verify_on_device(model, "compact", path, frames[:2000], cf)


# --- budgets and backend choice --------------------------------------------------------

def _export(model, out: Path, profile: str, **kw):
    return export_forest(model, out, model_id="t", extra_manifest=demo.manifest_extra(),
                         profile=profile, **kw)


@pytest.fixture(scope="module")
def demo_model(split) -> RandomForestClassifier:
    """The demo's forest: 10 trees of depth 8."""
    return train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)


def test_each_profile_ships_what_fits(demo_model, tmp_path: Path) -> None:
    """auto ships the compact forest on every profile (nothing allocated per frame); m2cgen
    only when asked for, where it fits, with its per-frame garbage in the manifest."""
    for name in ("esp32s3", "esp32"):
        c = _export(demo_model, tmp_path / name, name)
        assert c.backend == "compact" and sorted(p.name for p in c.dir.iterdir()) == [
            "build.sig", "forest.bin", "manifest.json", "model.py"]
        assert [b.backend for b in c.budgets] == ["compact"]
        b = c.manifest["budget"]
        assert b["fits"] and b["fast"] is True  # the viper walk, in the unix port
        assert b["ram_budget"] == profiles.PROFILES[name]["model_ram"]
        assert b["flash_bytes"] == (c.dir / "forest.bin").stat().st_size
        # deterministic figures: the arrays plus the walker module, ~2 floats per score()
        arrays = compact.from_sklearn(demo_model).array_bytes()
        assert arrays < b["ram_bytes"] < arrays + 8 * 1024
        assert b["alloc_per_call"] <= 64
        assert b["alloc_per_frame"] == 0  # core.intent's p_open: integer permille
    s3 = _export(demo_model, tmp_path / "m2cgen", "esp32s3", backend="m2cgen")
    assert s3.backend == "m2cgen" and sorted(p.name for p in s3.dir.iterdir()) == [
        "build.sig", "manifest.json", "model.mpy", "model.py"]
    assert s3.manifest["budget"]["alloc_per_call"] > 1000  # m2cgen builds lists per tree
    assert s3.manifest["budget"]["alloc_per_frame"] > 1000  # and so every frame
    report = {r.profile: r for r in budget.package_report(s3.dir)}
    assert report["esp32s3"].fits and not report["esp32"].fits
    assert report["esp32"].ram_bytes == s3.manifest["budget"]["ram_bytes"]


def test_forced_backend_that_does_not_fit_is_refused_with_numbers(demo_model, tmp_path) -> None:
    budget_b = profiles.PROFILES["esp32"]["model_ram"]
    with pytest.raises(CodegenError) as e:
        _export(demo_model, tmp_path / "m", "esp32", backend="m2cgen")
    msg = str(e.value)
    assert f"over the {budget_b} B model budget of the 96 KiB heap" in msg
    held = int(msg.split("holds ")[1].split(" B")[0])
    assert held > budget_b and budget.ram_note() in msg


def test_forest_too_big_for_a_profile_is_refused(split, tmp_path: Path) -> None:
    model = train.train_forest(split.train, n_estimators=100, max_depth=8, seed=0)
    with pytest.raises(CodegenError, match=r"(?s)does not fit the esp32 profile.*"
                       r"compact on esp32: holds \d+ B"):
        _export(model, tmp_path / "big", "esp32")
    assert not (tmp_path / "big" / "manifest.json").exists()  # nothing a flash could pick up


def test_compact_ram_same_at_either_heap_and_below_m2cgen(demo_model, tmp_path: Path) -> None:
    pkg = _export(demo_model, tmp_path / "p", "esp32s3", backend="m2cgen")
    r = measure_ram(compact_loader(compact_bin(demo_model, tmp_path)), "96K")
    assert r["fits"] and r["fast"] is True
    assert pkg.manifest["budget"]["ram_bytes"] > r["ram_bytes"]  # compact holds less
    tiny = budget.measure("compact", "esp32", compact_loader(compact_bin(demo_model, tmp_path)),
                          ["forest.bin"])
    assert tiny.fits and tiny.ram_bytes == r["ram_bytes"]  # same figure at either heap


def compact_bin(model, tmp_path: Path) -> Path:
    path = tmp_path / "forest.bin"
    path.write_bytes(compact.to_bytes(compact.from_sklearn(model)))
    return path


# --- the manifest ------------------------------------------------------------------------

def test_manifest_provenance_and_self_test(demo_model, split, tmp_path: Path) -> None:
    test_X = train.frames(split.test).X
    pkg = _export(demo_model, tmp_path / "c", "esp32", train_data=(split.train.X, split.train.y),
                  verify_X=test_X)
    m = json.loads((pkg.dir / "manifest.json").read_text())
    td = m["training_data"]
    assert td == data_hash(split.train.X, split.train.y) and td["rows"] == len(split.train.y)
    y2 = split.train.y.copy()
    y2[0] ^= 1
    assert data_hash(split.train.X, y2)["sha256"] != td["sha256"]
    assert m["verified"]["rows"] == len(split.train.y) + len(test_X)
    assert m["verified"]["decision_mismatches"] == 0 and m["verified"]["bit_equal_to_host"]
    assert m["verified"]["max_abs_error"] <= 1e-6
    assert m["compact"]["check"]["float32_decision_mismatches"] == 0
    st = m["self_test"]
    assert len(st["rows"]) == 3 and min(st["p1"]) < 0.5 < max(st["p1"])
    cf = compact.from_sklearn(demo_model)
    assert st["p1"] == compact.predict_proba(cf, np.asarray(st["rows"]))[:, 1].tolist()
    for key in ("features", "l_open", "l_close", "median_window_s", "classes", "sklearn",
                "m2cgen", "created", "model_id", "format", "files"):
        assert key in m, key


@pytest.mark.parametrize(("extra", "match"), [
    ({}, "must give emg_mode"),
    ({"features": {"emg_mode": 3, "rate_hz": 50, "channels": [1, 0, 2, 3, 4, 5, 6, 7],
                   "envelope_window": 40}}, "in order"),
    ({"features": {"emg_mode": 3, "rate_hz": 50, "channels": list(range(8))}},
     "envelope_window"),
    ({**demo.manifest_extra(), "l_open": 1200}, "permille"),
])
def test_export_refuses_a_spec_the_device_would_refuse(demo_model, tmp_path, extra,
                                                        match) -> None:
    with pytest.raises(CodegenError, match=match):
        export_forest(demo_model, tmp_path, model_id="x", extra_manifest=extra)


def test_m2cgen_arithmetic_model_and_single_precision(model, frames, tmp_path: Path) -> None:
    """The emulation of m2cgen's sums is what MicroPython's double build computes, and in
    single precision (the ESP32's floats) no decision moves, for either backend."""
    src = tmp_path / "model.py"
    src.write_text(generate_source(model))
    compile_mpy(src, tmp_path / "model.mpy")
    rows = frames[::5]
    P = predict(m2cgen_loader(tmp_path / "model.mpy"), rows, FRAMES_HEAP)
    np.testing.assert_array_equal(P, m2cgen_proba(model, rows))
    assert float32_decision_mismatches(model, "m2cgen", frames) == 0
    assert float32_decision_mismatches(model, "compact", frames,
                                       compact.from_sklearn(model)) == 0
