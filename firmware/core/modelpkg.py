"""Model package on flash: manifest, checksums, backend, self-test, atomic replacement.

    package/        the current package: manifest.json + the files it lists
    package.new/    an update being written (never loaded)
    package.old/    the previous package, only while an update is being made current

`load(root, emg_mode, hmac)` returns (score, manifest), `score(features)` giving the two
class probabilities and manifest["extractor"] the feature extractor the package's spec
asks for. Any problem (no package, truncated or corrupt file, unknown format, a feature
spec the device cannot compute from its EMG mode -- another mode, kind, definitions
version, rate, channel order, feature count or window --, bad donning reference figures,
a model that fails its self-test) raises ModelError with a reason; the caller records a
MODEL fault and runs button-only.

Only the clinic's packages run. `manifest.sig` holds HMAC-SHA256 (truncated to 16 bytes,
hex) under the device's own secret of `manifest.json`'s exact bytes, checked before the
JSON is even parsed: every field (class order, thresholds, feature spec, donning
reference and what the donning calibration corrects, backend, counter) and, through
their sizes and sha256, every file is authenticated. The folder may hold nothing but the
listed files, the manifest and its signature; names are plain (no path, no leading dot)
and end in .mpy or .bin, so no source file can sit where the model is imported from.
`package_counter` must not be below the highest one this device has run
(`package.counter`, written atomically once a package passed its self-test): an older
package, however genuine, is refused.

Updates (host/flash.py, emulated or over mpremote) write `package.new/` beside the
current package, then `commit(root)` reads every file back against the manifest and only
then swaps it in with two renames. Cut anywhere, the flash holds a loadable previous
package: before the swap `package/` is untouched; between the two renames only
`package.old/` exists, and `load` (read-only) and the next `commit` (which restores it)
both use it.
"""
import hashlib
import json
import os
import sys

from micropython import const

from core import atomic, auth, config, donning, featspec
from core.config import _join

PACKAGE_DIR = "package"
STAGING_DIR = "package.new"
PREVIOUS_DIR = "package.old"
MANIFEST = "manifest.json"
SIGNATURE = "manifest.sig"
COUNTER_FILE = "package.counter"
MANIFEST_MAX = const(16384)  # bytes: a manifest with its self-test rows is ~3 KB
NAME_MAX = const(32)
_DOMAIN = b"orthosis package\x00"  # a package MAC can never pass as a link message's
_NAME_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-."
LOADABLE = (".mpy", ".bin")
FORMAT = 2
BACKENDS = {"m2cgen": "model.mpy", "compact": "forest.bin", "native": "model.mpy"}
# MP_NATIVE_ARCH_* (py/persistentcode.h): sys.implementation._mpy >> 10 names the CPU a
# native module must be built for
ARCHS = {1: "x86", 2: "x64", 9: "xtensa", 10: "xtensawin", 11: "rv32imc", 12: "rv64imc"}
FRAME_HZ = featspec.FRAME_HZ  # every feature spec's frame rate (core.features)
SELF_TEST_TOL = 1e-4  # single-precision ports and m2cgen's 1/n average stay far inside


class ModelError(Exception):
    pass


def _sha256(path, buf):
    h = hashlib.sha256()
    size = 0
    mv = memoryview(buf)
    with open(path, "rb") as f:
        while True:
            n = f.readinto(buf)
            if not n:
                break
            h.update(mv[:n])
            size += n
    return h.digest(), size


def _exists(path):
    try:
        os.stat(path)
        return True
    except OSError:
        return False


def _rmtree(path):
    """Remove a package folder (flat: files only)."""
    if not _exists(path):
        return
    for name in os.listdir(path):
        os.remove(_join(path, name))
    os.rmdir(path)


def current_folder(root):
    """The package to boot: package/, or package.old/ if an update was cut mid-swap."""
    folder = _join(root, PACKAGE_DIR)
    if _exists(_join(folder, MANIFEST)):
        return folder
    old = _join(root, PREVIOUS_DIR)
    if _exists(_join(old, MANIFEST)):
        return old
    return folder


def signature(hmac, raw):
    """The package MAC of a manifest's bytes (host and device alike), as hex."""
    return hmac.mac(_DOMAIN, raw).hex()


def valid_name(name):
    """A file name a package may list: plain, short, .mpy or .bin (never source)."""
    return (isinstance(name, str) and 0 < len(name) <= NAME_MAX and name[0] != "."
            and all(c in _NAME_CHARS for c in name) and name.endswith(LOADABLE))


def _read_small(path, limit, what):
    try:
        size = os.stat(path)[6]
        if size > limit:
            raise ModelError("%s is %d bytes, more than %d" % (what, size, limit))
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        raise ModelError("no %s" % what)


def read_manifest(folder, hmac):
    """The manifest, once its signature under `hmac` (the device key) checks out."""
    raw = _read_small(_join(folder, MANIFEST), MANIFEST_MAX, "model package")
    if hmac is None:
        raise ModelError("device not provisioned: no key to check the package with")
    sig = _read_small(_join(folder, SIGNATURE), 64, "package signature (unsigned package)")
    if not auth.equal(signature(hmac, raw).encode(), sig.strip()):
        raise ModelError("package signature invalid: not signed with this device's key")
    try:
        manifest = json.loads(raw)
    except ValueError as e:
        raise ModelError("manifest unreadable: %s" % e)
    if not isinstance(manifest, dict):
        raise ModelError("manifest is not an object")
    if manifest.get("format") != FORMAT:
        raise ModelError("unknown package format %r" % (manifest.get("format"),))
    return manifest


def verify(folder, hmac):
    """Signature, format, the folder's contents and every listed file's size and sha256.
    Returns the manifest."""
    manifest = read_manifest(folder, hmac)
    backend = manifest.get("backend")
    entry = BACKENDS.get(backend) if isinstance(backend, str) else None
    if entry is None:
        raise ModelError("unknown model backend %r" % (backend,))
    files = manifest.get("files")
    if not isinstance(files, dict) or entry not in files:
        raise ModelError("manifest lists no %s" % entry)
    for name, meta in files.items():
        if not valid_name(name) or not isinstance(meta, dict):
            raise ModelError("bad file entry %r" % (name,))
    for name in os.listdir(folder):  # a model.py beside model.mpy would be what imports
        if name not in files and name != MANIFEST and name != SIGNATURE:
            raise ModelError("unlisted file %r in the package" % (name,))
    counter(manifest)
    buf = bytearray(512)
    for name, meta in files.items():
        try:
            digest, size = _sha256(_join(folder, name), buf)
        except OSError:
            raise ModelError("missing %s" % name)
        if size != meta.get("bytes") or digest.hex() != meta.get("sha256"):
            raise ModelError("%s fails its checksum" % name)
    return manifest


def check_spec(manifest, emg_mode, envelope_window):
    """The features the model was trained on must be ones this device computes from the
    EMG mode it runs (core.featspec.from_spec says why not). A spec without a `kind`
    (packages from before feature kinds) is the paper's envelope of the device's own
    configured window, as it was then. Returns the extractor."""
    spec = manifest.get("features")
    try:
        ex = featspec.from_spec(spec, emg_mode)
    except ValueError as e:
        raise ModelError(str(e))
    if "kind" not in spec and emg_mode == featspec.EMG_RAW and ex.window != envelope_window:
        raise ModelError("model wants a %r-sample envelope, device uses %r" % (
            ex.window, envelope_window))
    if manifest.get("n_features") != ex.n_features:
        raise ModelError("model wants %r features, device makes %d" % (
            manifest.get("n_features"), ex.n_features))
    if manifest.get("classes") != [0, 1] or manifest.get("open_index") not in (0, 1):
        raise ModelError("model classes %r / open_index %r" % (
            manifest.get("classes"), manifest.get("open_index")))
    for key in ("l_open", "l_close"):
        v = manifest.get(key)
        if not isinstance(v, int) or not 0 <= v <= 1000:
            raise ModelError("%s %r is not permille 0..1000" % (key, v))
    w = manifest.get("median_window_s")
    if not isinstance(w, (int, float)) or not 0 < w <= 10:
        raise ModelError("median_window_s %r out of range" % (w,))
    ref = manifest.get("donning_reference")
    if ref is not None:
        try:
            donning.check_means(ref, "donning_reference")
        except ValueError as e:
            raise ModelError(str(e))
    return ex


def _import_model(folder):
    """`folder`/model.mpy, by explicit path: for this one import sys.path is the package
    folder alone, then it is what it was (main.py pins it to the frozen modules: the
    package folder is never on it otherwise, and nothing on the flash's root can stand in
    for a firmware module). The model's own imports of the firmware (`from core import
    ...`) resolve through the already-loaded frozen packages."""
    saved = sys.path[:]
    sys.path[:] = [folder]
    try:
        sys.modules.pop("model", None)
        return __import__("model")
    except Exception as e:  # ValueError for an incompatible .mpy, MemoryError, ...
        raise ModelError("model import failed: %r" % (e,))
    finally:
        sys.path[:] = saved
        sys.modules.pop("model", None)  # the score function keeps what it needs alive


def _import_m2cgen(folder):
    score = getattr(_import_model(folder), "score", None)
    if score is None:
        raise ModelError("model has no score()")
    return score


def device_arch():
    """The native-code architecture of this MicroPython (None under CPython, or unknown)."""
    mpy = getattr(sys.implementation, "_mpy", None)
    return ARCHS.get(mpy >> 10) if mpy is not None else None


class _Native:
    """A native model module as score(): callable, with its integer permille()."""

    def __init__(self, module):
        self._score = module.score
        self.permille = module.permille

    def __call__(self, x):
        return self._score(x)


def _import_native(folder, manifest):
    native = manifest.get("native")
    arch = native.get("arch") if isinstance(native, dict) else None
    here = device_arch()
    if arch != here:  # machine code for another CPU would crash it, not fail cleanly
        raise ModelError("model is native code for %r, this device runs %r" % (arch, here))
    module = _import_model(folder)
    if not (hasattr(module, "score") and hasattr(module, "permille")):
        raise ModelError("native model has no score() and permille()")
    return _Native(module)


def _load_compact(folder, n):
    from core import forest

    try:
        f = forest.load(_join(folder, BACKENDS["compact"]))
    except forest.ForestError as e:
        raise ModelError("forest refused: %s" % e)
    except Exception as e:  # MemoryError, OSError
        raise ModelError("forest load failed: %r" % (e,))
    if f.n_features != n:
        raise ModelError("forest has %d features, manifest %d" % (f.n_features, n))
    return f  # callable like score(), with an integer permille() for core.intent


def counter(manifest):
    c = manifest.get("package_counter")
    if not isinstance(c, int) or isinstance(c, bool) or c < 1:
        raise ModelError("package_counter %r is not a positive integer" % (c,))
    return c


def installed_counter(root):
    """The highest package counter this device has run (0: none yet)."""
    try:
        with open(_join(root, COUNTER_FILE)) as f:
            text = f.read()
    except OSError:
        return 0
    try:
        return int(text)
    except ValueError:  # atomic writes never leave this: someone wrote it by hand
        raise ModelError("package counter file unreadable")


def check_device(manifest, device_id):
    """A package is signed for one device (`device_id` in the manifest: the id its INFO
    gave the host at install): a clinic's key is shared by its devices, and patient A's
    model must never drive patient B's hand (REVIEW11 R11-3). device_id: this device's,
    hex (None: not checked, for the host's own tools)."""
    if device_id is None:
        return
    want = manifest.get("device_id")
    if want != device_id:
        raise ModelError("package is for device %r, this is %s" % (want, device_id))


def check_rollback(root, manifest):
    c, floor = counter(manifest), installed_counter(root)
    if c < floor:
        raise ModelError("rollback refused: package %d is older than %d, already run" % (
            c, floor))
    return c


def load(root, emg_mode, hmac, envelope_window=None, device_id=None):
    """Returns (score, manifest); manifest["extractor"] is the feature extractor its spec
    asks for (core.features), built and checked here. hmac: the device key's
    (core.auth.Hmac; None when not provisioned: nothing loads). envelope_window: the
    device's (default: its config), which a package from before feature kinds must match
    (check_spec). device_id: this device's, hex: the signed manifest must name it
    (check_device)."""
    folder = current_folder(root)
    manifest = verify(folder, hmac)
    check_device(manifest, device_id)
    c = check_rollback(root, manifest)
    if envelope_window is None:
        envelope_window = config.load(root)[0]["envelope_window"]
    try:  # a signed manifest can still be wrong (a host bug): its fields' types, say
        ex = check_spec(manifest, emg_mode, envelope_window)
        n = manifest["n_features"]
        if manifest["backend"] == "compact":
            score = _load_compact(folder, n)
        elif manifest["backend"] == "native":
            score = _import_native(folder, manifest)
        else:
            score = _import_m2cgen(folder)
        _self_test(score, n, manifest.get("self_test"))
    except (TypeError, KeyError, IndexError, AttributeError) as e:
        raise ModelError("manifest field of the wrong type: %r" % (e,))
    if c > installed_counter(root):  # raises OSError (-> refused) if the flash will not
        atomic.write(_join(root, COUNTER_FILE), str(c).encode())
    manifest["extractor"] = ex
    return score, manifest


def _self_test(score, n, known):
    """A damaged model can load and fail only when run: run it before trusting it, on
    zeros and on the manifest's rows with their known P(class 1)."""
    rows = [[0] * n]
    want = [None]
    if isinstance(known, dict):
        rows += known.get("rows") or []
        want += known.get("p1") or []
    if len(rows) != len(want):
        raise ModelError("manifest self_test rows and p1 differ in length")
    for x, p1 in zip(rows, want):
        try:
            p = score(x)
            ok = len(p) == 2 and -1e-6 <= p[0] <= 1.000001 and abs(p[0] + p[1] - 1.0) < 1e-4
        except Exception as e:
            raise ModelError("model self-test failed: %r" % (e,))
        if not ok:
            raise ModelError("model self-test gave %r, not two probabilities" % (p,))
        if p1 is not None and abs(p[1] - p1) > SELF_TEST_TOL:
            raise ModelError("model self-test gave %r for a known %r" % (p[1], p1))


def recover(root):
    """Finish the effect of an update cut between its two renames: restore package.old/."""
    cur = _join(root, PACKAGE_DIR)
    old = _join(root, PREVIOUS_DIR)
    if not _exists(_join(cur, MANIFEST)) and _exists(_join(old, MANIFEST)):
        _rmtree(cur)
        os.rename(old, cur)


def commit(root, hmac, device_id=None):
    """Make package.new/ current once it is signed with the device key (`hmac`) for this
    device (`device_id`, hex, when given), every file reads back as its manifest says and
    it is no older than what the device has run. Returns the new manifest; raises
    ModelError (and changes nothing) if not."""
    recover(root)
    staging = _join(root, STAGING_DIR)
    manifest = verify(staging, hmac)
    check_device(manifest, device_id)
    check_rollback(root, manifest)
    cur = _join(root, PACKAGE_DIR)
    old = _join(root, PREVIOUS_DIR)
    _rmtree(old)
    if _exists(cur):
        os.rename(cur, old)
    os.rename(staging, cur)
    _rmtree(old)
    return manifest
