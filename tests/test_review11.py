"""Review of issue 11 (signed packages, no REPL, authenticated BLE): each defect found,
as a test that fails while the defect is there (REVIEW11.md, ids R11-n)."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from codegen import unixport
from core import link
from hil import maintenance
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RigError, RunResult
from host import flash as hflash
from host import package as hpackage


def _boot(flash: Path, split, seconds: float = 3.0, button: bool = False) -> RunResult:
    rec = split.test
    plant = Plant(PlantParams(), seed=3)
    plant.button = button
    rig = Rig(flash, plant, Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    return rig.run(seconds)


# --- R11-1: a module on the flash shadows the frozen firmware --------------------------

SHADOW_BOARD = '''
open("SHADOW_RAN", "w").write("ran")
from core import modelpkg
import json as _json

def _no_sig(folder, hmac):  # the signature check, gone
    with open(folder + "/manifest.json") as f:
        return _json.loads(f.read())

modelpkg.read_manifest = _no_sig
from boards.emu import Board
'''


def _marker(name: str) -> str:
    return f'open("SHADOW_{name}", "w").write("ran")\n'


def test_r11_1_a_board_py_on_the_flash_never_runs(make_flash, split) -> None:
    """The frozen image is meant to be the only code that runs at boot (threat-model: "no
    code from outside the image at boot"); `import board` and `from core import ...`
    search the flash's root before .frozen, so a board.py written to the flash runs as
    source and can switch the package signature off. Fixed: the frozen boot.py and main.py
    pin sys.path to ['.frozen'] first thing; the rig runs the frozen ones, as the port does.
    Planted too: core/modelpkg.py, drivers/ (a new module and one of the firmware's),
    boot.py and main.py on the flash: none runs, and the genuine package still loads."""
    if not unixport.select().frozen:
        pytest.skip("the 64-bit fallback interpreter has the firmware on the flash")
    flash = make_flash("emg")
    res = _boot(flash, split, 2.0)
    assert res.lines("MODEL loaded"), res.console[-5:]  # the package, loaded by path
    (flash / "board.py").write_text(SHADOW_BOARD)
    for rel in ("core/modelpkg.py", "core/app.py", "drivers/x.py", "drivers/ble_link.py",
                "boards/emu.py", "boot.py", "main.py", "bluetooth.py"):
        (flash / rel).parent.mkdir(exist_ok=True)
        (flash / rel).write_text(_marker(rel.replace("/", "_")))
    try:
        loaded = _boot(flash, split, 2.0).lines("MODEL loaded")
    except RigError as e:  # what the planted code did to the firmware
        loaded = [str(e)[-300:]]
    planted = sorted(p.name for p in flash.glob("SHADOW_*"))
    assert not planted and loaded, (planted, loaded)
    mf = flash / "package" / "manifest.json"
    m = json.loads(mf.read_text())
    m["open_index"] = 1 - m["open_index"]  # the first attack, no key
    mf.write_text(json.dumps(m))
    res = _boot(flash, split)
    ran = (flash / "SHADOW_RAN").exists()
    loaded = bool(res.lines("MODEL loaded"))
    assert not ran and not loaded, (ran, loaded, res.console[-5:])


# --- R11-2: the host signs whatever package folder it is handed ------------------------

FOREIGN_MODEL = '''
open("FOREIGN_RAN", "w").write("ran")  # any code, on the device, at every boot
from core import forest
_f = forest.load("package/forest.bin")

def score(x):
    return _f(x)
'''


def _foreign_code_package(package: Path, dest: Path) -> Path:
    """Someone else's m2cgen package: their model.mpy (bytecode: any code), no signature,
    no build.sig: what a stranger hands the clinic as `make flash PACKAGE=`."""
    from codegen.mpy import compile_mpy

    shutil.copytree(package, dest)
    for name in ("manifest.sig", "build.sig"):
        (dest / name).unlink(missing_ok=True)
    (dest / "model.py").write_text(FOREIGN_MODEL)
    compile_mpy(dest / "model.py", dest / "model.mpy")
    m = json.loads((dest / "manifest.json").read_text())
    m["backend"] = "m2cgen"
    data = (dest / "model.mpy").read_bytes()
    import hashlib
    m["files"]["model.mpy"] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (dest / "manifest.json").write_text(json.dumps(m))
    return dest


def test_r11_2_the_host_never_signs_code_it_did_not_build(make_flash, package, split,
                                                           tmp_path, capsys) -> None:
    """`orthosis evaluate` refuses to run a package's code unless this computer built it
    (build.sig), but `make flash PACKAGE=`, `python -m host.flash --package` and
    install_package_emulated sign any folder with the device key: a stranger's model.mpy
    becomes a clinic-signed package and runs on the device at every boot."""
    flash = make_flash("emg")  # provisioned, running the clinic's own package
    theirs = _foreign_code_package(package, tmp_path / "theirs")
    assert not hpackage.built_here(theirs)
    refused = None
    try:
        hflash.install_package_emulated(flash, theirs)
    except hflash.FlashError as e:
        refused = str(e)
    if refused is None:
        res = _boot(flash, split, 2.0)
        ran = (flash / "FOREIGN_RAN").exists()
        assert not ran, ("signed and installed; on the device it ran: " +
                         "; ".join(res.lines("MODEL loaded")))
    # Fixed: refused, with the reason; `make flash PACKAGE=` (python -m host.flash) exits 4
    assert refused and "not built on this computer" in refused, refused
    rc = hflash.main(["--flash", str(tmp_path / "f2"), "--build", str(tmp_path / "b"),
                      "--package", str(theirs)])
    assert rc == 4 and not (tmp_path / "f2" / "package").exists()
    assert "not built on this computer" in capsys.readouterr().err


# --- R11-3: a package signed for one device runs on another ----------------------------

def test_r11_3_a_package_signed_for_one_device_is_refused_by_another(
        image, package, split, tmp_path) -> None:
    """Every device of a clinic is provisioned from the same key file (`orthosis provision
    --key-file`, default ./orthosis.key; threat-model: "The clinic's key file protects every
    device provisioned with it"), and nothing in the signed manifest names the device: the
    package trained on patient A's EMG and signed for A's orthosis runs on patient B's."""
    from hil import demo

    clinic_key = os.urandom(32)
    conf = demo.device_config(PlantParams(), stroke_mm=20.0)
    conf.update(mode="emg")
    a = hflash.install_emulated(image, tmp_path / "a", package, conf, key=clinic_key)
    b = hflash.install_emulated(image, tmp_path / "b", None, conf, key=clinic_key)
    shutil.copytree(a / "package", b / "package")  # A's signed package, onto B's flash
    rec = split.test
    rig = Rig(b, Plant(PlantParams(), seed=3), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              device_id="e0e0e0e0e0e00002")
    res = rig.run(2.0)
    assert not res.lines("MODEL loaded"), res.lines("MODEL loaded")
    # Fixed: the install signs device_id (INFO's, the emulated board's here) into the
    # manifest and the device refuses another's (core.modelpkg.check_device) ...
    assert res.lines("package is for device 'e0e0e0e0e0e00001', this is e0e0e0e0e0e00002")
    # ... and the host will not install A's signed package on B either
    with pytest.raises(hflash.FlashError, match="signed for device e0e0e0e0e0e00001"):
        hflash.install_package_emulated(b, a / "package", key=clinic_key,
                                        device_id="e0e0e0e0e0e00002")
    hflash.install_package_emulated(b, package, key=clinic_key,  # built here: signed for B
                                    device_id="e0e0e0e0e0e00002")
    res = Rig(b, Plant(PlantParams(), seed=3), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              device_id="e0e0e0e0e0e00002").run(1.0)
    assert res.lines("MODEL loaded"), res.console[-5:]


# --- R11-4: maintenance hands a provisioned device's key to anyone with the button -----

def test_r11_4_maintenance_on_a_provisioned_device_needs_the_key(make_flash) -> None:
    """The REPL (mpremote: read secret.bin, rewrite anything) is handed over to any host
    on USB that powers the device on with the button held: no MAC is asked even when the
    device already has a key. The USB-cable attacker of the threat model (a visitor, a
    repair shop, a few minutes, can power-cycle) has the clinic-wide key then."""
    flash = make_flash("button", with_package=False)
    key = os.urandom(32)
    maintenance.provision(flash, key)  # a provisioned device, in service
    said: list[str] = []

    def stranger(port: str, rig: Rig) -> None:
        for k in (None, os.urandom(32)):  # no key (no MAC), then another key's MAC
            try:
                hflash.enter_repl(port, k)
                said.append("REPL handed over")
            except hflash.FlashError as e:
                said.append(f"refused: {e}")

    res = maintenance.session(flash, stranger, seconds=6.0)
    assert len(said) == 2 and all(s.startswith("refused") for s in said), (
        said, [ln for ln in res.console if "REPL" in ln])
    assert "provisioned" in said[0] and not res.lines("REPL (maintenance)")
    # Fixed: once the device has a key, its REPL needs the key (core.link); the clinic's
    # `make flash PORT= KEY=` signs the request with it (host.flash.enter_repl)
    said.clear()
    res = maintenance.session(flash, lambda port, rig: said.append(
        hflash.enter_repl(port, key) and "REPL handed over"), seconds=6.0)
    assert said == ["REPL handed over"] and res.lines("REPL (maintenance)")


# --- R11-5, R11-6: BLE ---------------------------------------------------------------

def _ble(flash: Path, split, host) -> RunResult:
    from hil.bleak_backend import backend_for
    from host.devlink import BleTransport, DeviceLink

    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=9), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              max_speed=10.0)
    out: list = []
    runner = threading.Thread(target=lambda: out.append(rig.run(30.0)), daemon=True)
    runner.start()
    try:
        time.sleep(1.0)
        host(lambda key: DeviceLink(BleTransport("orthosis", backend=backend_for(rig.host_radio)),
                                    key=key, timeout=10.0))
    finally:
        rig.stop()
        runner.join(timeout=120)
    return out[0]


def test_r11_5_no_provisioning_over_ble(make_flash, split) -> None:
    """threat-model.md: "a new secret only when signed with the current one, never over
    BLE"; `orthosis provision --ble` says "the device refuses it over BLE". It does not:
    a PROVISION signed with the current key is taken over the air, the new key in clear
    inside the just-works link (whose bonding an active MITM can sit in)."""
    flash = make_flash("button")
    key = hflash.emulated_key(flash)
    new = os.urandom(32)
    seen: list[str] = []

    def host(connect) -> None:
        dev = connect(key)
        dev.hello()
        try:
            dev.authed(link.PROVISION, new)
            seen.append("ACK")
        except Exception as e:  # Refused
            seen.append(f"refused {e}")
        dev.close()

    _ble(flash, split, host)
    assert (flash / "secret.bin").read_bytes() == key, seen


def test_r11_6_a_bonded_stranger_learns_nothing_about_the_wearer(make_flash, split) -> None:
    """MODEL_INFO is private (health data) over BLE, yet every HELLO's INFO carries the
    model id (the CLI makes it "<subject>-rf..d..": the wearer's study/patient id), the
    mode and the active faults to any stranger that bonds (just works)."""
    flash = make_flash("emg")
    seen: dict = {}

    key = hflash.emulated_key(flash)

    def host(connect) -> None:
        dev = connect(None)  # a stranger: no key
        info = dev.hello()
        seen["model"] = info.model
        seen["mode"] = info.mode
        seen["faults"] = info.faults
        seen["id"] = info.device_id.hex()
        dev.close()
        time.sleep(1.0)  # the device advertises again
        dev = connect(key)  # the clinic: proves the key (AUTH), then hears it all
        info = dev.hello()
        seen["clinic"] = (info.model, info.mode)
        dev.close()

    _ble(flash, split, host)
    assert not seen.get("model"), seen
    # Fixed: device id, nonce, provisioned and the replay counter only (core/service.py)
    assert seen["mode"] == link.MODE_WITHHELD and seen["faults"] == 0, seen
    assert seen["id"] == "e0e0e0e0e0e00001" and seen["clinic"] == ("test", 0), seen


# --- R11-7: the host install follows symlinks out of the package folder ----------------

def test_r11_7_a_symlink_in_a_package_never_copies_a_host_file(make_flash, package,
                                                               tmp_path) -> None:
    """listed_files checks the names (plain, .mpy/.bin), but signed_copy and the staging
    copy use shutil.copyfile, which follows a symlink: a stranger's package whose
    forest.bin is a link to a file of the clinic's computer (its host.key, the clinic's key
    file, a patient export) has that file written to the device's package.new/. The
    install then fails its checksum, "the previous one stays", and the copy stays too,
    readable in maintenance (R11-4)."""
    flash = make_flash("emg")
    clinic_secret = tmp_path / "clinic-home" / "host.key"
    clinic_secret.parent.mkdir()
    clinic_secret.write_bytes(b"CLINIC-SECRET-" + os.urandom(18).hex().encode())
    theirs = tmp_path / "theirs"
    shutil.copytree(package, theirs)
    for name in ("manifest.sig", "build.sig"):
        (theirs / name).unlink(missing_ok=True)
    (theirs / "forest.bin").unlink()
    (theirs / "forest.bin").symlink_to(clinic_secret)
    with pytest.raises(hflash.FlashError):
        hflash.install_package_emulated(flash, theirs)
    leaked = [p for p in flash.rglob("*") if p.is_file()
              and p.read_bytes() == clinic_secret.read_bytes()]
    assert not leaked, f"the clinic's file is on the device's flash: {leaked}"
    # Fixed (host/package.py read_regular): package files are opened O_NOFOLLOW, regular
    # files only, read once and bounded by their manifest size. Even a package this
    # computer built (sealed) is refused when one of its files is a link, here to an
    # identical copy (the seal and the signature pin the content; the link is refused as
    # a link) ...
    ours = tmp_path / "ours"
    shutil.copytree(package, ours)
    twin = tmp_path / "clinic-home" / "forest.bin"
    shutil.copyfile(ours / "forest.bin", twin)
    (ours / "forest.bin").unlink()
    (ours / "forest.bin").symlink_to(twin)
    with pytest.raises(hflash.FlashError, match="symbolic link"):
        hflash.install_package_emulated(flash, ours)
    # ... and an install that fails on the device leaves no package.new/ behind
    def flip(src: Path, dst: Path) -> None:
        data = bytearray(src.read_bytes())
        if src.name == "forest.bin":
            data[40] ^= 0x10
        dst.write_bytes(bytes(data))

    with pytest.raises(hflash.FlashError, match="checksum"):
        hflash.install_package_emulated(flash, package, copy=flip)
    assert not (flash / "package.new").exists()


# --- R11-8: a FIFO for a manifest hangs the host's install -----------------------------

def test_r11_8_a_package_of_special_files_is_refused_at_once(make_flash, package,
                                                             tmp_path) -> None:
    """The CLI refuses pipes and devices as inputs (issue 11: "non-regular files
    refused"), but the package path (make flash PACKAGE=, host.flash --package) reads
    manifest.json with read_bytes() before any size or type check: a FIFO blocks the
    install for ever (a link to /dev/zero would read until memory runs out)."""
    flash = make_flash("emg")
    theirs = tmp_path / "theirs"
    shutil.copytree(package, theirs)
    (theirs / "manifest.json").unlink()
    os.mkfifo(theirs / "manifest.json")
    done: list[str] = []

    def install() -> None:
        try:
            hflash.install_package_emulated(flash, theirs)
            done.append("installed")
        except Exception as e:
            done.append(f"refused: {e}")

    t = threading.Thread(target=install, daemon=True)
    t.start()
    t.join(5.0)
    hung = t.is_alive()
    if hung:  # unblock it: open the FIFO's other end and close it
        fd = os.open(theirs / "manifest.json", os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
        t.join(5.0)
    assert not hung, "the install blocked on the FIFO for 5 s"
    assert done and done[0].startswith("refused"), done


# --- R11-9: evaluate runs a planted __pycache__ instead of the model.py it checked ------

def test_r11_9_evaluate_runs_only_the_code_it_checked(package, split, tmp_path, monkeypatch,
                                                       capsys) -> None:
    """built_here() authenticates model.py's bytes, then evaluate imports it through
    importlib's SourceFileLoader, which runs __pycache__/model.cpython-3XX.pyc instead of
    the source whenever that file's header matches model.py's mtime and size (both in the
    attacker's hands). A package this computer built, copied back from a USB stick or a
    share with one extra file, runs the stranger's code on the clinic's computer."""
    import importlib.util
    from importlib._bootstrap_external import _code_to_timestamp_pyc

    from host import cli
    from host import session as se

    monkeypatch.setenv("ORTHOSIS_HOME", str(tmp_path / "home"))
    ours = tmp_path / "ours"
    shutil.copytree(package, ours)
    m = json.loads((ours / "manifest.json").read_text())
    m["backend"] = "m2cgen"  # an m2cgen package, built (and sealed) on this computer
    (ours / "manifest.json").write_text(json.dumps(m))
    (ours / "build.sig").unlink(missing_ok=True)
    hpackage.seal(ours)
    assert hpackage.built_here(ours)
    # the stranger adds one file and touches nothing else
    marker = tmp_path / "pwned"
    src = ours / "model.py"
    evil = compile(f"open({str(marker)!r}, 'w').write('ran')\n" + src.read_text(),
                   str(src), "exec")
    st = src.stat()
    pyc = Path(importlib.util.cache_from_source(str(src)))
    pyc.parent.mkdir(exist_ok=True)
    pyc.write_bytes(bytes(_code_to_timestamp_pyc(evil, int(st.st_mtime), st.st_size)))
    assert hpackage.built_here(ours)  # still "built here": model.py is unchanged
    session = se.write_session(tmp_path / "t.session.csv",
                               se.from_recording(split.test, {"subject": "12345"}))
    rc = cli.main(["evaluate", str(ours), str(session)])
    capsys.readouterr()
    assert not marker.exists(), f"the planted bytecode ran (exit {rc})"


# --- R11-10: an exception escaping main.py ------------------------------------------------

def test_r11_10_an_exception_escaping_main_py_resets_the_board(make_flash, split) -> None:
    """On a real board the esp32 port drops into the REPL when main.py ends with an
    exception (in Board(), App(), start(), App.run's re-raise, or a Ctrl-C before
    kbd_intr), and before wdt_start nothing resets it. Fixed: main.py's first statement is
    `try:`, and whatever escapes ends in board.reset(): motor off, clutch open, the reason
    on the console, machine.reset() (the emulator's process ends with RESET_EXIT and the
    rig powers it up again, as the board's reset does). Here Board() raises at every boot."""
    flash = make_flash("emg")
    rec = split.test
    rig = Rig(flash, Plant(PlantParams(), seed=3), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              boot_fault="test")
    res = rig.run(2.0)
    said = [ln for ln in res.console if ln.startswith("RESET after")]
    assert said and "injected at boot: test" in said[0], res.console[-5:]
    assert len(res.boots) >= 3 and [why for _, why in res.resets].count("reset") >= 2
    assert not res.trace.size or (res.trace["duty"].max() <= 0
                                  and res.trace["clutch"].max() == 0)
