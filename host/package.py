"""What a model package and a device's config.json carry, for every path that builds one
(`orthosis train`, `make flash`, the emulator's demo and study), and the package's
signature under the device key (core/modelpkg.py checks it on the device).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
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


def listed_files(folder: Path) -> tuple[dict[str, Any], list[str]]:
    """The manifest and the files it lists, each a plain name modelpkg accepts: a name
    with a path in it (`../secret.bin`) or a source file never leaves the host."""
    mf = Path(folder) / modelpkg.MANIFEST
    try:
        raw = mf.read_bytes()
    except OSError as e:
        raise PackageError(f"{folder}: not a model package ({e.strerror})") from None
    if len(raw) > modelpkg.MANIFEST_MAX:
        raise PackageError(f"{mf}: {len(raw)} bytes, more than a device reads")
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


def sign(folder: Path, key: bytes, counter: int | None = None) -> dict[str, Any]:
    """Set the package counter and write manifest.sig under the device key `key`, in
    place. Returns the manifest as signed."""
    folder = Path(folder)
    manifest, _ = listed_files(folder)
    manifest["package_counter"] = next_counter() if counter is None else int(counter)
    raw = (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()
    (folder / modelpkg.MANIFEST).write_bytes(raw)
    (folder / modelpkg.SIGNATURE).write_text(modelpkg.signature(auth.Hmac(key), raw) + "\n")
    return manifest


def signed_copy(package: Path, key: bytes, dest: Path, counter: int | None = None) -> Path:
    """`package`'s device files (listed ones and the manifest, nothing else) into `dest`,
    signed there. The source (a training output) stays as it was."""
    _, files = listed_files(package)
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for name in [*files, modelpkg.MANIFEST]:
        shutil.copyfile(Path(package) / name, dest / name)
    sign(dest, key, counter)
    return dest


def is_signed_by(folder: Path, key: bytes) -> bool:
    """manifest.sig verifies under `key` (the host checks what the device will)."""
    folder = Path(folder)
    try:
        raw = (folder / modelpkg.MANIFEST).read_bytes()
        sig = (folder / modelpkg.SIGNATURE).read_bytes().strip()
    except OSError:
        return False
    return auth.equal(modelpkg.signature(auth.Hmac(key), raw).encode(), sig)


# --- what this computer built ------------------------------------------------------------

BUILD_SEAL = "build.sig"  # host-only, beside model.py: never listed, never flashed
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


def _seal_mac(key: bytes, folder: Path, code: str) -> str:
    digests = [hashlib.sha256((folder / name).read_bytes()).digest()
               for name in (modelpkg.MANIFEST, code)]
    return auth.Hmac(key).mac(_BUILD_DOMAIN, code.encode(), *digests).hex()


def seal(folder: Path, code: str = "model.py") -> None:
    """Record that this computer built the package in `folder`: its manifest and the host
    copy of its code (`code`), under this computer's key."""
    key = host_key(create=True)
    assert key is not None
    (Path(folder) / BUILD_SEAL).write_text(f"{code} {_seal_mac(key, Path(folder), code)}\n")


def built_here(folder: Path, code: str = "model.py") -> bool:
    """`folder`'s manifest and `code` are exactly what this computer built."""
    folder = Path(folder)
    key = host_key()
    try:
        name, mac = (folder / BUILD_SEAL).read_text().split()
        return key is not None and name == code and auth.equal(
            _seal_mac(key, folder, code).encode(), mac.encode())
    except (OSError, ValueError):
        return False
