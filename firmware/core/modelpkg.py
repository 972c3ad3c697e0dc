"""Load the model package from flash: manifest, checksums, generated model module.

Any problem (missing, truncated, corrupt, unknown format, wrong feature spec) raises
ModelError with a reason; the caller records a MODEL fault and runs button-only.
"""
import hashlib
import json
import sys

from core.config import _join

PACKAGE_DIR = "package"
FORMAT = 1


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


def _hex(digest):
    return "".join("%02x" % b for b in digest)


def load(root, emg_mode):
    """Returns (score, manifest)."""
    folder = _join(root, PACKAGE_DIR)
    try:
        with open(_join(folder, "manifest.json")) as f:
            manifest = json.load(f)
    except OSError:
        raise ModelError("no model package")
    except ValueError as e:
        raise ModelError("manifest unreadable: %s" % e)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ModelError("unknown package format %r" % (manifest.get("format"),))
    spec = manifest.get("features") or {}
    if spec.get("emg_mode") != emg_mode:
        raise ModelError("model wants EMG mode %r, device runs %r" % (
            spec.get("emg_mode"), emg_mode))
    files = manifest.get("files") or {}
    if "model.mpy" not in files:
        raise ModelError("manifest lists no model.mpy")
    buf = bytearray(512)
    for name, meta in files.items():
        try:
            digest, size = _sha256(_join(folder, name), buf)
        except OSError:
            raise ModelError("missing %s" % name)
        if size != meta.get("bytes") or _hex(digest) != meta.get("sha256"):
            raise ModelError("%s fails its checksum" % name)
    sys.path.insert(0, folder)
    try:
        sys.modules.pop("model", None)
        module = __import__("model")
    except Exception as e:  # ValueError for an incompatible .mpy, MemoryError, ...
        raise ModelError("model import failed: %r" % (e,))
    finally:
        sys.path.pop(0)
    score = getattr(module, "score", None)
    if score is None:
        raise ModelError("model has no score()")
    _self_test(score, manifest.get("n_features", 8))
    return score, manifest


def _self_test(score, n):
    """A damaged .mpy can import and fail only when run: run it once before trusting it."""
    try:
        p = score([0] * n)
        ok = len(p) == 2 and -1e-6 <= p[0] <= 1.000001 and abs(p[0] + p[1] - 1.0) < 1e-4
    except Exception as e:
        raise ModelError("model self-test failed: %r" % (e,))
    if not ok:
        raise ModelError("model self-test gave %r, not two probabilities" % (p,))
