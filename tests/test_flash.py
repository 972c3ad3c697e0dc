"""Installing packages: atomic replacement in the emulated flash (a copy cut half way, a
power loss between the two renames, a corrupt staged file), the mpremote sequence for a
real board, the firmware's refusals at boot, and make flash / make run."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codegen import unixport
from codegen.export import export_forest
from core import auth, modelpkg
from hil import demo
from hil import run as hil_run
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import flash as hflash
from host import package as hpackage
from host import train


def _package(split, out: Path, model_id: str, trees: int, backend: str = "compact") -> Path:
    model = train.train_forest(split.train, n_estimators=trees, max_depth=6, seed=trees)
    return export_forest(model, out, model_id=model_id, extra_manifest=demo.manifest_extra(),
                         backend=backend, train_data=(split.train.X, split.train.y)).dir


@pytest.fixture(scope="module")
def packages(split, tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("pkgs")
    return _package(split, base / "a", "model-A", 3), _package(split, base / "b", "model-B", 4)


@pytest.fixture
def flashed(tmp_path, image, packages) -> Path:
    """An emulated flash running package A."""
    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    return hflash.install_emulated(image, tmp_path / "flash", packages[0], conf)


def _current_id(flash: Path) -> str:
    key = auth.Hmac(hflash.emulated_key(flash))
    _, manifest = modelpkg.load(str(flash), 0x03, key)  # the firmware's loader, in CPython
    return manifest["model_id"]


def _boot(flash: Path, split, seconds: float = 2.5):
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=0), Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    return rig.run(seconds)


def test_install_stages_verifies_and_commits(flashed, packages) -> None:
    pkg = flashed / "package"
    assert sorted(p.name for p in pkg.iterdir()) == ["forest.bin", "manifest.json",
                                                     "manifest.sig"]
    assert not (flashed / "package.new").exists() and not (flashed / "package.old").exists()
    assert _current_id(flashed) == "model-A"
    hflash.install_package_emulated(flashed, packages[1])
    assert _current_id(flashed) == "model-B"
    assert not (flashed / "package.old").exists()


def test_copy_cut_half_way_leaves_previous_model_running(flashed, packages, split) -> None:
    def cut(src: Path, dst: Path) -> None:
        data = src.read_bytes()
        dst.write_bytes(data[: len(data) // 2])  # power lost in the middle of this file
        raise OSError("power lost")

    with pytest.raises(OSError, match="power lost"):
        hflash.install_package_emulated(flashed, packages[1], copy=cut)
    staged = flashed / "package.new"
    assert staged.exists() and not (staged / "manifest.json").exists()
    assert _current_id(flashed) == "model-A"
    res = _boot(flashed, split)  # the real firmware, booting from this flash
    loaded = [ln for ln in res.console if " MODEL loaded" in ln]
    assert loaded and "model-A" in loaded[0], res.console[:10]
    assert not res.lines("model refused")
    hflash.install_package_emulated(flashed, packages[1])  # the next install completes
    assert _current_id(flashed) == "model-B" and not staged.exists()


def test_power_loss_between_the_renames(flashed, packages, monkeypatch) -> None:
    real = modelpkg.os.rename
    calls: list[tuple[str, str]] = []

    def rename(a: str, b: str) -> None:
        calls.append((a, b))
        if len(calls) == 2:  # package -> package.old done; package.new -> package not
            raise OSError("power lost")
        real(a, b)

    monkeypatch.setattr(modelpkg.os, "rename", rename)
    with pytest.raises(OSError):
        hflash.install_package_emulated(flashed, packages[1])
    monkeypatch.setattr(modelpkg.os, "rename", real)
    assert not (flashed / "package").exists() and (flashed / "package.old").exists()
    assert _current_id(flashed) == "model-A"  # boot falls back to package.old
    hflash.install_package_emulated(flashed, packages[1])  # recovers, then commits
    assert _current_id(flashed) == "model-B"
    assert not (flashed / "package.old").exists()


def test_corrupt_staged_copy_is_not_committed(flashed, packages) -> None:
    def flip(src: Path, dst: Path) -> None:
        data = bytearray(src.read_bytes())
        if src.name == "forest.bin":
            data[40] ^= 0x10
        dst.write_bytes(bytes(data))

    with pytest.raises(hflash.FlashError, match="forest.bin fails its checksum"):
        hflash.install_package_emulated(flashed, packages[1], copy=flip)
    assert _current_id(flashed) == "model-A"


# --- a real board over mpremote (its commands, with a stand-in for mpremote) -------------

class FakeMpremote:
    def __init__(self, package: Path, wrong: str | None = None):
        self.calls: list[list[str]] = []
        self.package = package
        self.wrong = wrong

    def __call__(self, args):
        args = list(args)
        self.calls.append(args)
        out = ""
        if args[:3] == ["fs", "--no-verbose", "sha256sum"]:
            name = args[3].rsplit("/", 1)[1]
            data = (self.package / name).read_bytes()
            if name == self.wrong:
                data = data[:-1]
            out = hashlib.sha256(data).hexdigest() + "\n"
        elif args[0] == "exec" and "commit" in args[1]:
            out = "COMMITTED x\n"
        return subprocess.CompletedProcess(args, 0, out, "")


def test_mpremote_install_copies_reads_back_then_commits(image, packages, tmp_path) -> None:
    pkg = packages[1]
    fake = FakeMpremote(pkg)
    key = bytes(range(32))
    fake.package = hflash.hpackage.signed_copy(pkg, key, tmp_path / "signed", counter=7)
    hflash.install_device(image, "/dev/ttyACM0", fake.package, {"mode": "emg"}, run=fake,
                          repl=None, key=key)
    verbs = [c[0] if c[0] != "fs" else " ".join(c[:2] if c[1] != "--no-verbose" else c[:3])
             for c in fake.calls]
    assert verbs[:2] == ["fs cp", "fs cp"]  # image folders, image files
    first_hash = verbs.index("fs --no-verbose sha256sum")
    commit = next(i for i, c in enumerate(fake.calls) if c[0] == "exec" and "commit" in c[1])
    stage = next(i for i, c in enumerate(fake.calls) if c[0] == "exec" and "mkdir" in c[1])
    copy = next(i for i, c in enumerate(fake.calls) if c[-1] == ":package.new/")
    assert stage < copy < first_hash < commit
    assert verbs.count("fs --no-verbose sha256sum") == 3  # forest.bin, manifest.json, .sig
    assert fake.calls[-1] == ["reset"]


def test_mpremote_readback_mismatch_never_commits(image, packages, tmp_path) -> None:
    key = bytes(range(32))
    signed = hflash.hpackage.signed_copy(packages[1], key, tmp_path / "signed")
    fake = FakeMpremote(signed, wrong="forest.bin")
    with pytest.raises(hflash.FlashError, match="reads back as"):
        hflash.install_device(image, "/dev/ttyACM0", signed, run=fake, repl=None, key=key)
    assert not [c for c in fake.calls if c[0] == "exec" and "commit" in c[1]]


# --- what the firmware refuses at boot -----------------------------------------------------

def _edit(flash: Path, fn, sign: bool = True) -> None:
    """Change the installed manifest; sign: as the clinic would (a genuine package that
    the device must still refuse for what it says), else as anyone with the flash could."""
    path = flash / "package" / "manifest.json"
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))
    if sign:
        hpackage.sign(flash / "package", hflash.emulated_key(flash),
                      counter=m["package_counter"])


def _load(flash: Path):
    return modelpkg.load(str(flash), 0x03, auth.Hmac(hflash.emulated_key(flash)))


@pytest.mark.parametrize(("change", "reason"), [
    (lambda m: m.update(format=3), "unknown package format 3"),
    (lambda m: m["features"].update(emg_mode=1), "EMG mode 1, device runs 3"),
    (lambda m: m["features"].update(rate_hz=100), "100 Hz frames"),
    (lambda m: m["features"].update(channels=[7, 6, 5, 4, 3, 2, 1, 0]), "channel order"),
    (lambda m: m["features"].update(envelope_window=30), "envelope_window 30 differ"),
    (lambda m: m["features"].update(version=1), "feature definitions v1, device has v2"),
    (lambda m: m["features"].update(kind="wavelet"), "unknown feature kind 'wavelet'"),
    (lambda m: m["features"].update(kind="td", deadband=2, n_features=32),
     "td makes 32 features, model wants 8|model wants 8 features, device makes 32"),
    (lambda m: m["features"].update(window=300, envelope_window=300), "4..255 samples"),
    (lambda m: m.update(donning_reference=[[1] * 8, [2] * 7, None]), "open means"),
    (lambda m: m.update(backend="tflite"), "unknown model backend"),
    (lambda m: m["self_test"]["p1"].__setitem__(0, 0.25 + m["self_test"]["p1"][0] / 2),
     "self-test gave"),
])
def test_package_refused(flashed, change, reason) -> None:
    _edit(flashed, change)
    with pytest.raises(modelpkg.ModelError, match=reason):
        _load(flashed)


@pytest.mark.parametrize("change", [
    lambda m: m["features"].update(window=24, envelope_window=24),
    lambda m: m.update(donning_reference=[[0] * 8, [9] * 8, [9] * 8]),
    lambda m: m.update(donning={"gains": "channel", "rotate": False}),
])
def test_feature_spec_and_donning_data_are_covered_by_the_signature(flashed, change) -> None:
    """The features the device computes and the donning reference it calibrates against
    are manifest fields: changed by anyone without the key, the package is refused."""
    _load(flashed)
    _edit(flashed, change, sign=False)
    with pytest.raises(modelpkg.ModelError, match="package signature invalid"):
        _load(flashed)


def test_truncated_forest_with_matching_checksum_refused(flashed) -> None:
    blob = (flashed / "package" / "forest.bin").read_bytes()[:-6]
    (flashed / "package" / "forest.bin").write_bytes(blob)
    _edit(flashed, lambda m: m["files"].update({"forest.bin": {
        "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}}))
    with pytest.raises(modelpkg.ModelError, match="forest refused: forest file"):
        _load(flashed)


def test_device_refuses_mismatched_spec_and_never_moves(flashed, split) -> None:
    _edit(flashed, lambda m: m["features"].update(emg_mode=1))
    res = _boot(flashed, split, 4.0)
    assert [ln for ln in res.console if "model refused: model wants EMG mode 1" in ln]
    assert res.trace["duty"].max() <= 0
    assert len(res.telemetry) == 0 or np.all(res.telemetry["command"] == 0)


# --- make flash, make run -------------------------------------------------------------------

def test_flash_and_run_commands(tmp_path, packages, capsys) -> None:
    fl = tmp_path / "flash"
    assert hflash.main(["--package", str(packages[0]), "--flash", str(fl),
                        "--build", str(tmp_path / "build")]) == 0
    assert (fl / "package" / "forest.bin").exists() and (fl / "main.py").exists()
    if unixport.select().frozen:  # the firmware is in the interpreter, as in a product build
        assert sorted(p.name for p in fl.iterdir()) == ["config.json", "main.py", "package",
                                                        "secret.bin"]
    else:
        assert (fl / "core" / "forest_viper.mpy").exists()  # native walk for this host's port
    assert hil_run.main(["--flash", str(fl), "--seconds", "2"]) == 0
    out = capsys.readouterr().out
    assert "backend compact" in out and "MODEL loaded model-A" in out
    shutil.rmtree(fl / "package")
    assert hil_run.main(["--flash", str(fl), "--seconds", "1.5"]) == 1  # says so
    out = capsys.readouterr().out
    assert "model refused: no model package" in out and "does not run EMG control" in out
