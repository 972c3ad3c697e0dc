"""What a model package and a device's config.json carry, for every path that builds one
(`orthosis train`, `make flash`, the emulator's demo and study), and the package's
signature under the device key (core/modelpkg.py checks it on the device).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
import time
from pathlib import Path
from typing import Any

from host.firmware import use_firmware

use_firmware()
from core import auth, config, featspec, modelpkg, myo  # noqa: E402


class PackageError(ValueError):
    """A package that is malformed, unsigned, signed with another key or unsafe to use."""

FRAME_HZ = 50  # host.evaluate.FRAME_HZ (kept here: evaluate loads the scoring code)


def manifest_extra(emg_mode: int, l_open: int, l_close: int,
                   training: dict[str, Any] | None = None, *,
                   spec: dict[str, Any] | None = None, reference: list | None = None,
                   donning: dict[str, Any] | None = None) -> dict[str, Any]:
    """Feature spec, control parameters and provenance the package carries to the device:
    the features the model was trained on (``spec``, core.featspec; default the paper's
    for the mode), the training donning's calibration figures and how the device
    calibrates against them (core.donning). All of it sits in the manifest, so the
    package's signature covers it."""
    sp = dict(spec) if spec is not None else featspec.spec(featspec.default_kind(emg_mode))
    if sp.get("emg_mode") != emg_mode:
        raise PackageError(f"feature spec for EMG mode {sp.get('emg_mode')}, training data "
                           f"is mode {emg_mode:#04x}")
    extra: dict[str, Any] = {
        "features": sp,
        "l_open": int(l_open), "l_close": int(l_close),
        "median_window_s": config.DEFAULTS["median_window_s"],
    }
    if reference is not None:
        extra["donning_reference"] = [None if r is None else [int(v) for v in r]
                                      for r in reference]
        extra["donning"] = dict(donning or {"gains": "channel", "rotate": True})
    if training is not None:
        extra["training"] = training
    return extra


def trained_extra(emg_mode: int, tr: Any, training: dict[str, Any] | None = None
                  ) -> dict[str, Any]:
    """manifest_extra for a host.training result: its spec, donning reference and
    options, thresholds and median filter."""
    extra = manifest_extra(emg_mode, tr.l_open, tr.l_close, training, spec=tr.spec,
                           reference=tr.reference, donning=tr.donning or None)
    extra["median_window_s"] = float(tr.median_window_s)
    return extra


def default_manifest_extra() -> dict[str, Any]:
    """Raw mode, with the firmware's default thresholds."""
    cfg = config.DEFAULTS
    return manifest_extra(myo.EMG_RAW, cfg["l_open"], cfg["l_close"])


def device_config(stroke_mm: float, loadcell_counts_per_n: float) -> dict[str, Any]:
    """What calibration writes to config.json: EMG control in raw mode, and the device's
    own calibration (stroke, load-cell gain), without which it refuses to actuate."""
    return {"mode": "emg", "emg_mode": 0x03, "stroke_mm": stroke_mm,
            "loadcell_counts_per_n": loadcell_counts_per_n}


def next_counter() -> int:
    """A package counter for a new signature: milliseconds since 1970, so a package signed
    later is always newer (the device refuses one older than it has run)."""
    return int(time.time() * 1000)


# Any one file of a package the host reads: far above a device's flash budget (a package
# is tens of KB), far below what would hurt the host. model.py (m2cgen's host copy of the
# code, never flashed) may be larger.
FILE_MAX = 1 << 20
CODE_MAX = 16 << 20
SIG_MAX = 64


def read_regular(path: Path, limit: int, size: int | None = None) -> bytes:
    """A package file's bytes, read once: opened without following a symbolic link
    (O_NOFOLLOW) and without blocking on a FIFO (O_NONBLOCK), refused unless it is a
    regular file of at most `limit` bytes (of exactly `size`, when given), and never more
    than that read (REVIEW11 R11-7, R11-8: a link to the clinic's key file, a FIFO, a link
    to /dev/zero). Raises PackageError."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        if e.errno == errno.ELOOP or Path(path).is_symlink():
            raise PackageError(f"{path}: a symbolic link: a package holds regular files "
                               "only") from None
        raise PackageError(f"{path}: cannot be read ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise PackageError(f"{path}: not a regular file (a pipe, device or folder): "
                               "a package holds regular files only")
        if st.st_size > limit:
            raise PackageError(f"{path}: {st.st_size} bytes, more than {limit}")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise PackageError(f"{path}: more than {limit} bytes")
    if size is not None and len(data) != size:
        raise PackageError(f"{path}: {len(data)} bytes, the manifest says {size}")
    return data


def _parse(raw: bytes, mf: Path) -> tuple[dict[str, Any], list[str]]:
    try:
        manifest = json.loads(raw)
        files = list(manifest["files"])
    except (ValueError, KeyError, TypeError) as e:
        raise PackageError(f"{mf}: not a package manifest ({e})") from None
    bad = [n for n in files if not modelpkg.valid_name(n)]
    if bad:
        raise PackageError(f"{mf}: lists {bad[0]!r}: package files are plain .mpy or .bin "
                           "names inside the package folder")
    return manifest, files


def _read_manifest(folder: Path) -> bytes:
    mf = Path(folder) / modelpkg.MANIFEST
    if not Path(folder).is_dir() or not (mf.exists() or mf.is_symlink()):
        raise PackageError(f"{folder}: not a model package (no {modelpkg.MANIFEST})")
    return read_regular(mf, modelpkg.MANIFEST_MAX)


def listed_files(folder: Path) -> tuple[dict[str, Any], list[str]]:
    """The manifest and the files it lists, each a plain name modelpkg accepts: a name
    with a path in it (`../secret.bin`) or a source file never leaves the host. The
    manifest is read as read_regular reads (a regular file, at most MANIFEST_MAX bytes)."""
    mf = Path(folder) / modelpkg.MANIFEST
    return _parse(_read_manifest(folder), mf)


def read_package(folder: Path) -> tuple[bytes, dict[str, bytes]]:
    """(the manifest's bytes, {listed name: its bytes}): every file read once by
    read_regular, each exactly the size its manifest entry gives."""
    folder = Path(folder)
    raw = _read_manifest(folder)
    manifest, files = _parse(raw, folder / modelpkg.MANIFEST)
    out: dict[str, bytes] = {}
    for name in files:
        meta = manifest["files"][name]
        size = meta.get("bytes") if isinstance(meta, dict) else None
        if not isinstance(size, int) or isinstance(size, bool) or not 0 <= size <= FILE_MAX:
            raise PackageError(f"{folder / modelpkg.MANIFEST}: {name!r} has no size in bytes")
        out[name] = read_regular(folder / name, FILE_MAX, size)
    return raw, out


def _write_package(dest: Path, raw: bytes, files: dict[str, bytes],
                   sig: bytes | None = None) -> Path:
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for name, data in files.items():
        (dest / name).write_bytes(data)
    (dest / modelpkg.MANIFEST).write_bytes(raw)
    if sig is not None:
        (dest / modelpkg.SIGNATURE).write_bytes(sig)
    return dest


def sign(folder: Path, key: bytes, counter: int | None = None,
         device_id: str | None = None) -> dict[str, Any]:
    """Set the package counter (and `device_id`, the hex id of the one device it is for:
    core.modelpkg.check_device) and write manifest.sig under the device key `key`, in
    place, unchecked: the primitive under signed_copy (which signs only what this
    computer built), for a folder the caller made itself. Returns the manifest as signed."""
    folder = Path(folder)
    manifest, _ = listed_files(folder)
    manifest["package_counter"] = next_counter() if counter is None else int(counter)
    if device_id is not None:
        manifest["device_id"] = _device_id(device_id)
    raw = (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()
    (folder / modelpkg.MANIFEST).write_bytes(raw)
    (folder / modelpkg.SIGNATURE).write_text(modelpkg.signature(auth.Hmac(key), raw) + "\n")
    return manifest


def _device_id(device_id: str) -> str:
    d = str(device_id).lower()
    if len(d) != 16 or any(c not in "0123456789abcdef" for c in d):
        raise PackageError(f"device id {device_id!r} is not 8 bytes in hex")
    return d


def signed_copy(package: Path, key: bytes, dest: Path, counter: int | None = None,
                device_id: str | None = None) -> Path:
    """`package`'s device files (listed ones and the manifest, nothing else) into `dest`,
    signed there, if this computer built it (REVIEW11 R11-2: the host never turns a
    stranger's code into a clinic-signed package): the seal (`build.sig`) is checked over
    the very bytes that are copied. Raises PackageError otherwise. The source (a training
    output) stays as it was."""
    contents = built_contents(package)
    raw = contents.pop(modelpkg.MANIFEST)
    _, files = _parse(raw, Path(package) / modelpkg.MANIFEST)
    _write_package(dest, raw, {n: contents[n] for n in files})
    sign(dest, key, counter, device_id)
    return dest


def _signature_ok(raw: bytes, sig: bytes, key: bytes) -> bool:
    return auth.equal(modelpkg.signature(auth.Hmac(key), raw).encode(), sig.strip())


def _read_signature(folder: Path) -> bytes | None:
    path = Path(folder) / modelpkg.SIGNATURE
    if not (path.exists() or path.is_symlink()):
        return None
    return read_regular(path, SIG_MAX)


def copy_for_device(package: Path, key: bytes, dest: Path,
                    device_id: str | None = None) -> Path:
    """What an install writes to the device `device_id` (hex; None: whichever), into
    `dest`: a package already signed with `key` for that device as it is (manifest,
    signature and listed files, nothing else), else a copy signed for it of one this
    computer built (signed_copy). Every file read once, regular files only, bounded
    (read_regular). Raises PackageError for anything else: a stranger's package, or one
    signed for another device that this computer did not build (R11-3)."""
    sig = _read_signature(package)
    want = None if device_id is None else _device_id(device_id)
    if sig is not None:
        raw, files = read_package(package)
        if _signature_ok(raw, sig, key):
            made_for = json.loads(raw).get("device_id")
            if want is None or made_for == want:
                return _write_package(dest, raw, files, sig)
            if not (Path(package) / BUILD_SEAL).exists():
                raise PackageError(f"{package}: signed for device {made_for}, not this one "
                                   f"({want}): a patient's model runs on their own device "
                                   "only")
    seal_file = Path(package) / BUILD_SEAL
    if not (seal_file.exists() or seal_file.is_symlink()):
        raise PackageError(f"{package}: not built on this computer (no build seal, "
                           f"{BUILD_SEAL}) and not signed with this device's key: not signed, "
                           "not installed. Train it here (`orthosis train`), or have the "
                           "clinic that built it sign it")
    return signed_copy(package, key, dest, device_id=want)  # checks the seal: says why


def is_signed_by(folder: Path, key: bytes) -> bool:
    """manifest.sig verifies under `key` (the host checks what the device will)."""
    try:
        sig = _read_signature(folder)
        raw = _read_manifest(folder)
    except PackageError:
        return False
    return sig is not None and _signature_ok(raw, sig, key)


# --- what this computer built ------------------------------------------------------------

BUILD_SEAL = "build.sig"  # host-only, beside model.py: never listed, never flashed
CODE = "model.py"  # the host copy of a package's code (m2cgen's source), never flashed
_BUILD_DOMAIN = b"orthosis build\x00"


def host_key_path() -> Path:
    """This computer's own key for its build records: $ORTHOSIS_HOME/host.key, default
    ~/.local/share/orthosis/host.key (created 0600 at the first build)."""
    home = os.environ.get("ORTHOSIS_HOME") or str(Path.home() / ".local/share/orthosis")
    return Path(home) / "host.key"


def host_key(create: bool = False) -> bytes | None:
    path = host_key_path()
    try:
        key = path.read_bytes()
        return key if len(key) == auth.KEY_LEN else None
    except FileNotFoundError:
        if not create:
            return None
    path.parent.mkdir(parents=True, exist_ok=True)
    key = os.urandom(auth.KEY_LEN)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return key


def _seal_mac(key: bytes, contents: dict[str, bytes]) -> str:
    parts: list[bytes] = [b"v2\0"]
    for name in sorted(contents):
        parts += [name.encode() + b"\0", hashlib.sha256(contents[name]).digest()]
    return auth.Hmac(key).mac(_BUILD_DOMAIN, *parts).hex()


def _sealed_names(folder: Path) -> list[str]:
    _, files = listed_files(folder)
    code = [CODE] if (Path(folder) / CODE).is_file() else []
    return sorted({modelpkg.MANIFEST, *files, *code})


def _read_sealed(folder: Path, names: list[str]) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for name in names:
        limit = modelpkg.MANIFEST_MAX if name == modelpkg.MANIFEST else (
            CODE_MAX if name == CODE else FILE_MAX)
        out[name] = read_regular(Path(folder) / name, limit)
    return out


def seal(folder: Path) -> None:
    """Record that this computer built the package in `folder`: its manifest, every file
    the manifest lists (model.mpy, forest.bin: what would be signed for a device) and the
    host copy of its code (model.py, when there is one), by sha256 under this computer's
    key. Written last by codegen/export.py."""
    key = host_key(create=True)
    assert key is not None
    names = _sealed_names(folder)
    mac = _seal_mac(key, _read_sealed(folder, names))
    (Path(folder) / BUILD_SEAL).write_text(f"v2 {','.join(names)} {mac}\n")


def built_contents(folder: Path) -> dict[str, bytes]:
    """The sealed files of a package this computer built, {name: bytes}, read once each
    and checked against the seal over exactly those bytes (use them, never a second read:
    no race). Raises PackageError if `folder` is not exactly what this computer built: no
    seal, another computer's, a file changed, added to the manifest or a link."""
    folder = Path(folder)
    key = host_key()
    try:
        text = read_regular(folder / BUILD_SEAL, 4096).decode("ascii")
        version, listed, mac = text.split()
        names = listed.split(",")
    except (PackageError, UnicodeDecodeError, ValueError):
        raise PackageError(f"{folder}: no build seal ({BUILD_SEAL}) of this computer's") \
            from None
    if key is None or version != "v2" or modelpkg.MANIFEST not in names or any(
            n not in (CODE, modelpkg.MANIFEST) and not modelpkg.valid_name(n) for n in names):
        raise PackageError(f"{folder}: not built on this computer")
    contents = _read_sealed(folder, names)
    if not auth.equal(_seal_mac(key, contents).encode(), mac.encode()):
        raise PackageError(f"{folder}: not built on this computer (or changed since): "
                           "its code is neither run nor signed here")
    _, files = _parse(contents[modelpkg.MANIFEST], folder / modelpkg.MANIFEST)
    if any(n not in contents for n in files):  # a seal always covers them: not one of ours
        raise PackageError(f"{folder}: its build seal does not cover every listed file")
    return contents


def built_here(folder: Path) -> bool:
    """`folder`'s manifest, listed files and code are exactly what this computer built."""
    try:
        built_contents(folder)
        return True
    except PackageError:
        return False
