"""Build the firmware image and install it, with a model package, into a board's flash.

The image is what the device runs: every firmware module compiled by mpy-cross (the
device never compiles source, which would not fit its heap; viper modules as native code
for the board's CPU), the chosen board module as `board.mpy`, and `main.py` as source
(MicroPython boots it by name). The emulated board's flash is a folder; a real board gets
the same tree over mpremote.

The model package is replaced atomically, the same way on both (core/modelpkg.py): its
files are written to `package.new/` beside the current `package/`, read back against the
manifest, and only then swapped in by `modelpkg.commit` (the firmware's own code: run by
CPython on the emulated flash, by the device itself over mpremote). A copy cut half way
leaves the previous package current.

    python -m host.flash [--profile esp32s3] [--flash build/flash] [--package DIR]
    python -m host.flash --port /dev/ttyACM0        # a real board, over mpremote
    python -m hil.run [--flash build/flash] [--seconds 20]   # boot it in the emulator
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from codegen import unixport
from codegen.measure import unix_march
from codegen.mpy import compile_mpy, find_tool, is_native
from host.firmware import use_firmware

use_firmware()
from core import auth, link, modelpkg  # noqa: E402
from host import package as hpackage  # noqa: E402

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
BOARDS = ("esp32s3", "emu")
EMU_BLUETOOTH = Path(__file__).resolve().parent.parent / "hil" / "mp" / "bluetooth.py"
EMU_DEVICE_ID = "e0e0e0e0e0e00001"  # the emulated board's id unless the rig says otherwise
# (boards/emu.py, hil.rig.Rig.device_id): what an emulated install signs a package for


def native_arch(board: str) -> str:
    """mpy-cross -march for a board: the ESP32-S3's Xtensa, or this host's CPU for the
    emulator (the unix port runs natively)."""
    if board == "esp32s3":
        return "xtensawin"
    return unix_march() or ""  # read from the unix port itself; "": it has no native emitter


def build_image(board: str, out: Path, march: str | None = None,
                frozen: bool | None = None) -> Path:
    """The filesystem part of the firmware for `board`, into `out` (emptied first). Returns
    `out`.

    frozen: the board's MicroPython has the firmware frozen in (firmware/manifest.py), so
    the image is main.py alone. Default: the emulator's interpreter says
    (codegen.unixport); a stock esp32 MicroPython on a real board has nothing frozen.
    Otherwise every module is compiled here without line-number tables (mpy-cross -X
    no-source-lines): about 2 KB less heap for the whole app. A traceback still names the
    file and the function of every frame (only the line reads 1), and the firmware never
    prints one while running: the loop logs repr(e) and carries on."""
    if board not in BOARDS:
        raise ValueError(f"unknown board {board!r}; choose one of {', '.join(BOARDS)}")
    if frozen is None:
        frozen = board == "emu" and unixport.select().frozen
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    shutil.copy2(FIRMWARE / "main.py", out / "main.py")
    if frozen:
        return out
    if march is None:  # native/viper code must target the CPU that will run it
        march = native_arch(board)
    for pkg in ("core", "drivers"):
        for src in sorted((FIRMWARE / pkg).glob("*.py")):
            if not march and is_native(src.read_bytes()):
                continue  # e.g. core/forest_viper: core/forest falls back to bytecode
            _compile(src, out / pkg / (src.stem + ".mpy"), march)
    _compile(FIRMWARE / "boards" / f"{board}.py", out / "board.mpy", march)
    if board == "emu":  # the unix port has no radio: the emulator's bluetooth module
        _compile(EMU_BLUETOOTH, out / "bluetooth.mpy", march)
    return out


def _compile(src: Path, dst: Path, march: str) -> None:
    compile_mpy(src, dst, march=march or None, source_lines=False)


def install_emulated(
    image: Path, flash: Path, package: Path | None = None, config: dict | None = None,
    *, verify: bool = True, key: bytes | None = None, device_id: str = EMU_DEVICE_ID,
) -> Path:
    """Copy an image (and a model package, and config.json) into an emulated flash.

    `key`: the device secret, as the clinic's provisioning leaves it (secret.bin). A package
    needs one (it is signed with it): without `key`, the flash's own secret, or a new one
    as if the device had been provisioned at the factory (emulated_key reads it back).
    The package goes in atomically and only if it verifies (install_package_emulated);
    verify=False plants it as it is instead (plant_package), for tests that need a corrupt
    package on the flash to see the firmware refuse it. device_id: the board the package
    is signed for (the rig's Rig.device_id)."""
    flash.mkdir(parents=True, exist_ok=True)
    for item in image.iterdir():
        dst = flash / item.name
        if item.is_dir():
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(item, dst)
        else:
            shutil.copy2(item, dst)
    if key is None and package is not None:
        key = emulated_key(flash, create=True)
    if key is not None:
        (flash / link.SECRET_FILE).write_bytes(key)
    if package is not None:
        if verify:
            install_package_emulated(flash, package, device_id=device_id)
        else:
            plant_package(flash, package, device_id=device_id)
    if config is not None:
        (flash / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True))
    return flash


def emulated_key(flash: Path, create: bool = False) -> bytes:
    """The emulated device's secret (what the clinic's key file holds for a real one)."""
    path = Path(flash) / link.SECRET_FILE
    if path.is_file():
        return path.read_bytes()
    if not create:
        raise FlashError(f"{flash}: the device has no key: provision it first "
                         "(`orthosis provision`, in maintenance mode)")
    key = os.urandom(32)
    Path(flash).mkdir(parents=True, exist_ok=True)
    path.write_bytes(key)
    return key


def flash_bytes(flash: Path) -> int:
    return sum(p.stat().st_size for p in flash.rglob("*") if p.is_file())


class FlashError(RuntimeError):
    """An install that did not complete; the board keeps its previous package."""


def package_files(package: Path) -> list[str]:
    """What a package puts on the device: the files its manifest lists (plain names, never
    a path out of the package folder), the manifest and, once signed, its signature."""
    try:
        manifest, files = hpackage.listed_files(package)
    except hpackage.PackageError as e:
        raise FlashError(f"package not installed, the previous one stays: {e}") from None
    if manifest.get("format") != modelpkg.FORMAT:
        raise FlashError(f"{package}: package format {manifest.get('format')!r}, this "
                         f"firmware reads {modelpkg.FORMAT}")
    sig = [modelpkg.SIGNATURE] if (Path(package) / modelpkg.SIGNATURE).is_file() else []
    return [*files, modelpkg.MANIFEST, *sig]


@contextmanager
def signed(package: Path, key: bytes, device_id: str | None = None) -> Iterator[Path]:
    """`package` as the device will take it, in a temporary folder of regular files this
    process wrote: as it is if signed with `key` already, else a signed copy if this
    computer built it (its build seal; the training output is left unsigned). Anything else
    is refused (REVIEW11 R11-2: the host never signs a stranger's code), and so is a file
    that is a link, a pipe or a device, or of another size than its manifest says (R11-7,
    R11-8): FlashError, nothing copied. device_id: the device it is signed for (R11-3)."""
    package_files(package)  # refuse a bad file list before reading anything else
    with tempfile.TemporaryDirectory() as tmp:
        try:
            pkg = hpackage.copy_for_device(package, key, Path(tmp) / "package", device_id)
        except hpackage.PackageError as e:
            raise FlashError(f"package not installed, the previous one stays: {e}") from None
        yield pkg


def install_package_emulated(flash: Path, package: Path,
                             copy: Callable[[Path, Path], object] = shutil.copyfile,
                             key: bytes | None = None,
                             device_id: str = EMU_DEVICE_ID) -> dict:
    """Stage `package` in flash/package.new, verify it there, make it current. Returns the
    manifest. `copy` is the file copy (a test cuts it half way to play a power loss);
    `key` the device key (default: the emulated device's own, emulated_key); `device_id`
    the board's (the package is signed for it alone)."""
    root = str(flash)
    key = emulated_key(flash) if key is None else key
    with signed(package, key, device_id) as pkg:
        names = package_files(pkg)
        modelpkg.recover(root)
        staging = Path(flash) / modelpkg.STAGING_DIR
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        try:
            for name in names:
                copy(pkg / name, staging / name)
            # the firmware's check: signature, file list, sha256s, no rollback
            return modelpkg.commit(root, auth.Hmac(key), device_id)
        except modelpkg.ModelError as e:  # refused: nothing of it stays on the flash (R11-7)
            shutil.rmtree(staging, ignore_errors=True)
            raise FlashError(f"package not installed, the previous one stays: {e}") from e
        except OSError:  # the flash went away mid-write (a power cut): nothing can remove
            raise  # it now; the next install's recover() and staging do
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise


def plant_package(flash: Path, package: Path, sign: bool = True,
                  device_id: str = EMU_DEVICE_ID) -> None:
    """Put a package's files in flash/package as they are, unchecked: a corrupted flash,
    for tests of the firmware's own refusal. Never the way to install a model. sign: with
    the emulated device's key first (else as it is: unsigned, or signed by someone else)."""
    dst = Path(flash) / modelpkg.PACKAGE_DIR
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    if sign:
        with signed(package, emulated_key(flash, create=True), device_id) as pkg:
            for name in package_files(pkg):
                shutil.copyfile(pkg / name, dst / name)
        return
    for name in package_files(package):
        shutil.copyfile(Path(package) / name, dst / name)


# --- a real board over mpremote --------------------------------------------------------

Runner = Callable[[Sequence[str]], subprocess.CompletedProcess]

STAGE_SCRIPT = (
    "import os\n"
    "from core import modelpkg\n"
    "modelpkg.recover('/')\n"
    "modelpkg._rmtree('/' + modelpkg.STAGING_DIR)\n"
    "os.mkdir('/' + modelpkg.STAGING_DIR)\n"
)
COMMIT_SCRIPT = (  # the device checks the signature with its own key, never sent
    "from core import link, modelpkg\n"
    "import board\n"
    "try:\n"
    "    m = modelpkg.commit('/', link.Auth('/').hmac, board.device_id().hex())\n"
    "except Exception:\n"  # refused: nothing of it stays on the flash
    "    modelpkg._rmtree('/' + modelpkg.STAGING_DIR)\n"
    "    raise\n"
    "print('COMMITTED', m['model_id'])\n"
)
CLEANUP_SCRIPT = (
    "from core import modelpkg\n"
    "modelpkg._rmtree('/' + modelpkg.STAGING_DIR)\n"
)


def _mpremote_runner(port: str) -> Runner:
    tool = str(find_tool("mpremote"))

    def run(args: Sequence[str]) -> subprocess.CompletedProcess:
        return subprocess.run([tool, "connect", port, *args], capture_output=True, text=True,
                              timeout=300, check=False)
    return run


def _ok(res: subprocess.CompletedProcess, what: str) -> str:
    if res.returncode != 0:
        raise FlashError(f"mpremote {what} failed ({res.returncode}): "
                         f"{(res.stderr or res.stdout).strip()[-800:]}")
    return res.stdout


def enter_repl(port: str, key: bytes | None = None) -> str:
    """Ask the device for its REPL over the host link. A shipping device has none: it
    hands the port over only in maintenance mode (powered on with its button held), and,
    once provisioned, only to a host that signs the request with its key (`key`, the
    clinic's key file): physical presence alone opens only a device with no key yet.
    Returns the device's id (hex), which a package is then signed for."""
    from host.devlink import DeviceLink, LinkError, Refused, SerialTransport

    try:
        with DeviceLink(SerialTransport(port), key=key) as dev:
            info = dev.hello()
            if key is not None and info.provisioned:
                dev.authed(link.REPL)
            else:  # no key to sign with: the device decides (it refuses if it has one)
                dev.request(link.body(link.REPL), (link.ACK,))
            return info.device_id.hex()
    except Refused as e:
        if e.reason == link.R_DENIED:
            raise FlashError("the device is not in maintenance mode: switch it off, hold "
                             "its button while switching it on, and flash again") from e
        raise FlashError("the device is provisioned: it opens its REPL only to a host "
                         "with its key (the clinic's key file: KEY= / --key-file)") from e
    except LinkError as e:
        raise FlashError(f"no device answers on {port}: {e}") from e


def install_device(image: Path, port: str, package: Path | None = None,
                   config: dict | None = None, run: Runner | None = None,
                   repl: Callable[[str, bytes | None], str | None] | None = enter_repl,
                   key: bytes | None = None, device_id: str | None = None) -> None:
    """Install an image and a package on a real board with mpremote, the package atomically:
    copied to :package.new/, every file's sha256 read back from the device's flash and
    compared with the host's, then committed by the device's own modelpkg.commit (which
    checks the manifest again) and the board reset. The board must be in maintenance
    mode: `repl` asks it to hand its USB port to the REPL first, signed with `key` (a
    provisioned device asks for it). `key`: the clinic's key for this device, which also
    signs the package (the device refuses any other)."""
    if package is not None and key is None:
        raise FlashError("a package is signed with the device's key: give the clinic's key "
                         "file (--key-file)")
    if repl is not None:  # the device's id from its INFO: the package is signed for it
        device_id = repl(port, key) or device_id
    run = run or _mpremote_runner(port)
    image = Path(image)
    dirs = [str(p) for p in sorted(image.iterdir()) if p.is_dir()]
    files = [str(p) for p in sorted(image.iterdir()) if p.is_file()]
    if dirs:
        _ok(run(["fs", "cp", "-r", *dirs, ":"]), "copy of the image folders")
    if files:
        _ok(run(["fs", "cp", *files, ":"]), "copy of the image files")
    if config is not None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.json"
            path.write_text(json.dumps(config, indent=1, sort_keys=True))
            _ok(run(["fs", "cp", str(path), ":config.json"]), "copy of config.json")
    if package is not None:
        assert key is not None
        with signed(package, key, device_id) as pkg:
            _install_package_device(run, pkg)
    _ok(run(["reset"]), "reset")


def _install_package_device(run: Runner, package: Path) -> None:
    """Stage, copy, read back every sha256, then let the device commit it."""
    names = package_files(package)
    _ok(run(["exec", STAGE_SCRIPT]), "staging")
    try:
        _copy_and_commit(run, package, names)
    except FlashError:  # a failed install leaves no package.new/ on the board
        run(["exec", CLEANUP_SCRIPT])
        raise


def _copy_and_commit(run: Runner, package: Path, names: list[str]) -> None:
    staging = f":{modelpkg.STAGING_DIR}/"
    _ok(run(["fs", "cp", "-f", *[str(Path(package) / n) for n in names], staging]),
        "copy of the package")
    for name in names:  # `package` is signed()'s own copy: regular files this process wrote
        want = hashlib.sha256((Path(package) / name).read_bytes()).hexdigest()
        out = _ok(run(["fs", "--no-verbose", "sha256sum", staging + name]),
                  f"read-back of {name}")
        got = out.strip().splitlines()[-1].strip() if out.strip() else ""
        if got != want:
            raise FlashError(f"{name} reads back as {got or 'nothing'} on the board, not "
                             f"{want}: package not committed, the previous one stays")
    out = _ok(run(["exec", COMMIT_SCRIPT]), "commit")
    if "COMMITTED" not in out:
        raise FlashError(f"the board did not commit the package: {out.strip()[-800:]}")


# --- make flash / make run ----------------------------------------------------------------

def _default_package(build: Path, profile: str, session: str) -> Path:
    """The last package `make replay` trained (build/demo/package), else one trained the
    same way for `profile` into build/flash-package."""
    demo_pkg = build / "demo" / "package"
    if (demo_pkg / "manifest.json").exists():
        made_for = json.loads((demo_pkg / "manifest.json").read_text()).get("profile")
        if made_for == profile:
            return demo_pkg
        print(f"flash: {demo_pkg} was built for {made_for!r}, not {profile!r}: training one")
    from codegen.export import export_forest
    from host import data, package, train

    out = build / "flash-package"
    split = data.split_session(data.session_folder(session))
    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    export_forest(model, out, model_id=f"{session}-rf10d8s0",
                  extra_manifest=package.default_manifest_extra(), profile=profile,
                  train_data=(split.train.X, split.train.y),
                  verify_X=train.frames(split.test).X)
    return out


def _print_package(pkg: Path) -> None:
    try:  # a regular file, bounded: a FIFO or a link to /dev/zero is refused here already
        m, _ = hpackage.listed_files(pkg)
    except hpackage.PackageError as e:
        raise FlashError(f"package not installed: {e}") from None
    b = m.get("budget") or {}
    print(f"package {pkg}: {m['model_id']}, backend {m['backend']}, profile {m.get('profile')}, "
          f"RAM {b.get('ram_bytes')}/{b.get('ram_budget')} B, flash "
          f"{b.get('flash_bytes')}/{b.get('flash_budget')} B ({b.get('ram_note', '')})")


def _flash(args: argparse.Namespace) -> int:
    from host import package

    build = Path(args.build)
    pkg = Path(args.package) if args.package else _default_package(build, args.profile,
                                                                    args.session)
    _print_package(pkg)
    cfg = package.device_config(args.stroke_mm, args.counts_per_n)
    if args.port:
        from host.devlink import load_key

        key_path = Path(args.key_file)
        if not key_path.is_file():
            raise SystemExit(f"flash: {key_path}: no key file: the package is signed with "
                             "the device's key (`orthosis provision --key-file` made it)")
        image = build_image("esp32s3", build / "image-esp32s3")
        install_device(image, args.port, pkg, cfg, key=load_key(key_path))
        print(f"installed {image} and {pkg} on {args.port}")
        return 0
    image = build_image("emu", build / "image-emu")
    flash = install_emulated(image, Path(args.flash), pkg, cfg)
    print(f"installed {image} and {pkg} into the emulated flash {flash} "
          f"({flash_bytes(flash)} bytes); `make run` boots it")
    return 0


def main(argv: list[str] | None = None) -> int:
    from core import config

    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m host.flash", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="esp32s3")
    ap.add_argument("--session", default="12345-1",
                    help="myo-readings session (under ORTHOSIS_DATA) to train on")
    ap.add_argument("--build", default="build")
    ap.add_argument("--flash", default="build/flash", help="emulated flash folder")
    ap.add_argument("--package", help="package folder (default: the last trained one)")
    ap.add_argument("--port", help="serial port of a real board (mpremote)")
    ap.add_argument("--key-file", default="clinic.key",
                    help="the device's key, which signs the package (with --port; default "
                         "clinic.key)")
    ap.add_argument("--stroke-mm", type=float, default=20.0,
                    help="the hand's stroke, from calibration (default 20)")
    ap.add_argument("--counts-per-n", type=float,
                    default=config.DEFAULTS["loadcell_counts_per_n"],
                    help="the load cell's gain, from calibration (default: the emulator's)")
    args = ap.parse_args(argv)
    try:
        return _flash(args)
    except (FlashError, hpackage.PackageError) as e:  # refused: exit 4, as the CLI's
        print(f"flash: {e}", file=sys.stderr)
        return 4


if __name__ == "__main__":
    sys.exit(main())
