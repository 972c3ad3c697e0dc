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


def _make_run(flash, profile: str, capsys, seconds: float = 6.0) -> tuple[int, str]:
    """`make run PROFILE=...` on an emulated flash (hil.run): exit code and its output."""
    from hil import run

    rc = run.main(["--profile", profile, "--flash", str(flash), "--seconds", str(seconds)])
    return rc, capsys.readouterr().out


def test_make_run_says_esp32_runs_emg_control_only_when_it_does(tmp_path, image,
                                                               esp32_package, capsys):
    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    flash = install_emulated(image, tmp_path / "flash", esp32_package.dir, conf)
    rc, out = _make_run(flash, "esp32", capsys)
    assert rc == 0 and "run: esp32 runs EMG control" in out, out[-600:]
    # the same flash judged as another profile's: its package was not built for that one
    rc, out = _make_run(flash, "esp32s3", capsys)
    assert rc == 1 and "built for esp32, not esp32s3" in out, out[-600:]


def test_make_run_fails_when_the_myo_link_never_comes_up(make_flash, capsys):
    """An armband address the board never reaches (the emulated armband is c0ffee000001):
    no error line, 0 EMG frames, EMG_TIMEOUT latched for the whole run. It once said
    "runs EMG control (model loaded, Myo link up)" and exited 0."""
    flash = make_flash("emg", myo_address="aabbccddeeff")
    rc, out = _make_run(flash, "esp32s3", capsys)
    assert " 0 frames" in out, out[-600:]
    assert rc == 1, out[-600:]
    verdict = out.strip().splitlines()[-1]
    assert verdict.startswith("run: esp32s3 does not run EMG control:"), verdict
    assert "Myo link never came up" in verdict and "EMG_TIMEOUT" in verdict, verdict


def test_make_run_fails_when_the_board_boots_in_button_mode(make_flash, capsys):
    """Button mode streams and classifies (the monitor's OPENs are no actuation), so only
    the boot mode and what is armed tell: it once said "runs EMG control"."""
    flash = make_flash("button")
    rc, out = _make_run(flash, "esp32s3", capsys)
    assert "BOOT mode=1" in out, out[-600:]
    assert rc == 1 and "runs EMG control" not in out, out[-400:]
    assert "not booted in EMG mode" in out.strip().splitlines()[-1]


def test_make_run_fails_when_the_ble_host_link_is_not_started(tmp_path, image, split,
                                                              esp32_package):
    """The esp32 profile is BLE central, host link and model: a board whose host link did
    not start (its buffers refused, E BLE ... not started) once passed as "runs EMG
    control" (REVIEW helper-23, at a 48 KiB heap). The run's own record, with that line."""
    from hil import run

    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    flash = install_emulated(image, tmp_path / "flash", esp32_package.dir, conf)
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=0),
              Replay(rec.emg, rec.rate_hz, rec.emg_mode, loop=True), profile="esp32")
    res = rig.run(6.0)
    assert run.judge(res, "esp32", "esp32") == []
    boot = next(ln for ln in res.console if " BOOT " in ln).split(" ", 1)[0]
    res.console.append(f"{boot} E BLE host link over BLE not started: MemoryError()")
    why = run.judge(res, "esp32", "esp32")
    assert any("host link over BLE not started" in w for w in why), why
