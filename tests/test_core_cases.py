"""Firmware core and driver modules: every case under CPython, then the same files under
the MicroPython unix port (192 KiB heap)."""

import shutil

import pytest

from tests.mpcases import MICROPYTHON, ROOT, cases, run_case, run_micropython

MODULES = [
    "myo_cases", "intent_cases", "control_cases", "app_cases", "hx711_cases", "alloc_cases",
    "frames_cases", "forest_cases", "calibrate_cases", "features_cases", "donning_cases",
    "safety_cases", "review9_cases", "control_law_cases", "link_cases", "package_cases",
    "app_fault_cases", "service_cases", "safety_bounds_cases", "release_homing_cases",
    "schema_cases", "protocol_cases", "package_bounds_cases", "telemetry_cases",
    "features_viper_cases",
]
PAIRS = [(m, n) for m in MODULES for n in cases(m)]


@pytest.mark.parametrize(("module", "name"), PAIRS)
def test_cpython(module: str, name: str, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ORTHO_TMP", str(tmp_path))
    run_case(module, name)


@pytest.mark.parametrize("module", MODULES)
def test_micropython(module: str, tmp_path) -> None:
    assert MICROPYTHON.exists(), f"no MicroPython unix port at {MICROPYTHON}"
    proc = run_micropython(module, tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for name in cases(module):
        assert f"PASS {name}" in proc.stdout, out


# the cases that swap a viper helper for its bytecode twin, and the heap-locked frame path
BYTECODE_MODULES = ["frames_cases", "link_cases", "telemetry_cases", "alloc_cases",
                    "features_viper_cases"]


@pytest.mark.parametrize("module", BYTECODE_MODULES)
def test_micropython_without_native_code(module: str, tmp_path) -> None:
    """The firmware as host.flash builds it for a CPU mpy-cross has no -march for: no
    core/*_viper module, so core.frames, core.telemetry and core.forest run bytecode."""
    firmware = tmp_path / "firmware"
    shutil.copytree(ROOT / "firmware", firmware, ignore=shutil.ignore_patterns("*_viper.py"))
    proc = run_micropython(module, tmp_path, firmware_dir=firmware)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for name in cases(module):
        assert f"PASS {name}" in proc.stdout, out
