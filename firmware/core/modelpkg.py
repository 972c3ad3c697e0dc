"""Model package on flash: manifest, checksums, backend, self-test, atomic replacement.

    package/        the current package: manifest.json + the files it lists
    package.new/    an update being written (never loaded)
    package.old/    the previous package, only while an update is being made current

`load(root, emg_mode)` returns (score, manifest), `score(features)` giving the two class
probabilities and manifest["extractor"] the feature extractor the package's spec asks for.
Any problem (no package, truncated or corrupt file, unknown format, a feature spec the
device cannot compute from its EMG mode -- another mode, kind, definitions version, rate,
channel order, feature count or window --, a model that fails its self-test) raises
ModelError with a reason; the caller records a MODEL fault and runs button-only.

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

from core import donning, featspec
from core.config import _join

PACKAGE_DIR = "package"
STAGING_DIR = "package.new"
PREVIOUS_DIR = "package.old"
FORMAT = 2
BACKENDS = {"m2cgen": "model.mpy", "compact": "forest.bin"}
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
    if _exists(_join(folder, "manifest.json")):
        return folder
    old = _join(root, PREVIOUS_DIR)
    if _exists(_join(old, "manifest.json")):
        return old
    return folder


def read_manifest(folder):
    try:
        with open(_join(folder, "manifest.json")) as f:
            manifest = json.load(f)
    except OSError:
        raise ModelError("no model package")
    except ValueError as e:
        raise ModelError("manifest unreadable: %s" % e)
    if not isinstance(manifest, dict):
        raise ModelError("manifest is not an object")
    if manifest.get("format") != FORMAT:
        raise ModelError("unknown package format %r" % (manifest.get("format"),))
    return manifest


def verify(folder):
    """Manifest format and every listed file's size and sha256. Returns the manifest."""
    manifest = read_manifest(folder)
    backend = manifest.get("backend")
    entry = BACKENDS.get(backend) if isinstance(backend, str) else None
    if entry is None:
        raise ModelError("unknown model backend %r" % (backend,))
    files = manifest.get("files")
    if not isinstance(files, dict) or entry not in files:
        raise ModelError("manifest lists no %s" % entry)
    buf = bytearray(512)
    for name, meta in files.items():
        if "/" in name or name == "manifest.json" or not isinstance(meta, dict):
            raise ModelError("bad file entry %r" % (name,))
        try:
            digest, size = _sha256(_join(folder, name), buf)
        except OSError:
            raise ModelError("missing %s" % name)
        if size != meta.get("bytes") or digest.hex() != meta.get("sha256"):
            raise ModelError("%s fails its checksum" % name)
    return manifest


def check_spec(manifest, emg_mode):
    """The features the model was trained on must be ones this device computes from the
    EMG mode it runs (core.featspec.from_spec says why not). Returns the extractor."""
    try:
        ex = featspec.from_spec(manifest.get("features"), emg_mode)
    except ValueError as e:
        raise ModelError(str(e))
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


def _import_m2cgen(folder):
    sys.path.insert(0, folder)
    try:
        sys.modules.pop("model", None)
        module = __import__("model")
    except Exception as e:  # ValueError for an incompatible .mpy, MemoryError, ...
        raise ModelError("model import failed: %r" % (e,))
    finally:
        sys.path.pop(0)
        sys.modules.pop("model", None)  # the score function keeps what it needs alive
    score = getattr(module, "score", None)
    if score is None:
        raise ModelError("model has no score()")
    return score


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
    return f.score


def load(root, emg_mode):
    """Returns (score, manifest); manifest["extractor"] is the feature extractor its spec
    asks for (core.features), built and checked here."""
    folder = current_folder(root)
    manifest = verify(folder)
    ex = check_spec(manifest, emg_mode)
    n = manifest["n_features"]
    if manifest["backend"] == "compact":
        score = _load_compact(folder, n)
    else:
        score = _import_m2cgen(folder)
    _self_test(score, n, manifest.get("self_test"))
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
    if not _exists(_join(cur, "manifest.json")) and _exists(_join(old, "manifest.json")):
        _rmtree(cur)
        os.rename(old, cur)


def commit(root):
    """Make package.new/ current once every file reads back as its manifest says.
    Returns the new manifest; raises ModelError (and changes nothing) if it does not."""
    recover(root)
    staging = _join(root, STAGING_DIR)
    manifest = verify(staging)
    cur = _join(root, PACKAGE_DIR)
    old = _join(root, PREVIOUS_DIR)
    _rmtree(old)
    if _exists(cur):
        os.rename(cur, old)
    os.rename(staging, cur)
    _rmtree(old)
    return manifest
