"""core.modelpkg at the edges package_cases leaves: every field compared the other way
round too (a value below and above what the device runs), sizes and checksums declared
wrong by one, unlisted files sorting before the manifest, the self-test's own edges and
sys.path left as found. Under CPython and MicroPython; a module of its own for the port's
192 KiB heap."""
import json
import os
import sys

from fakeboard import raises
from package_cases import HMAC, _package, _refused, _root

from core import modelpkg


def _edit(root, **changes):
    """The package with its manifest's fields changed (None: removed), signed again."""
    p = _package(root)
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    for k, v in changes.items():
        m[k] = v
    return _package(root, raw=json.dumps(m).encode())


def test_each_spec_field_is_refused_above_and_below_the_devices():
    root = _root("pkgbound_spec")
    spec = {"emg_mode": 3, "rate_hz": 50, "channels": list(range(8)), "envelope_window": 40}

    def with_spec(**kw):
        s = dict(spec)
        s.update(kw)
        return {"features": s}

    for changes, why, mode in (
        (with_spec(emg_mode=3), "model wants EMG mode 3, device runs 1", 1),
        (with_spec(rate_hz=25), "model wants 25 Hz frames, device makes 50", 3),
        (with_spec(channels=list(range(7))), "model wants channel order", 3),
        ({"n_features": 7}, "model wants 7 features, device makes 8", 3),
        (with_spec(envelope_window=80), "model wants a 80-sample envelope, device uses 40", 3),
        ({"classes": [0]}, "model classes [0] / open_index 1", 3),
        ({"median_window_s": -1}, "median_window_s -1 out of range", 3),
    ):
        _package(root, **changes)
        _refused(root, why, emg_mode=mode)
    _package(root, open_index=0)  # class 0 may be the open one
    assert modelpkg.load(root, 3, HMAC, 40)[1]["open_index"] == 0
    _package(root, nf=9)  # a forest of 9 features under a manifest of 8
    _refused(root, "forest has 9 features, manifest 8")


def test_declared_sizes_and_checksums_are_exact():
    root = _root("pkgbound_sum")
    p = _package(root)
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    size = m["files"]["forest.bin"]["bytes"]
    for bytes_, sha in ((size + 1, None), (size - 1, None), (size, "ff" * 32)):
        f = dict(m["files"]["forest.bin"])
        f["bytes"] = bytes_
        if sha is not None:
            f["sha256"] = sha
        _package(root, raw=json.dumps(dict(m, files={"forest.bin": f})).encode())
        _refused(root, "forest.bin fails its checksum")


def test_unlisted_files_are_refused_whatever_their_name_sorts_as():
    root = _root("pkgbound_unlisted")
    for name in ("a.py", "main.py", "manifest.jsoo", "manifest.sih", "z.py"):
        p = _package(root)
        with open(p + "/" + name, "w") as f:
            f.write("x = 1\n")
        _refused(root, "unlisted file %r in the package" % name)
        os.remove(p + "/" + name)
    modelpkg.load(root, 3, HMAC, 40)


def test_names_may_start_with_any_allowed_character_but_a_dot():
    for name in ("-a.bin", "_a.bin", "0.mpy", "Z.bin"):
        assert modelpkg.valid_name(name), name
    assert not modelpkg.valid_name(".a.bin")


def test_small_files_up_to_their_limit_exactly():
    root = _root("pkgbound_small")
    with open(root + "/ten", "wb") as f:
        f.write(b"0123456789")
    assert modelpkg._read_small(root + "/ten", 10, "ten") == b"0123456789"
    try:
        modelpkg._read_small(root + "/ten", 9, "ten")
    except modelpkg.ModelError as e:
        assert str(e) == "ten is 10 bytes, more than 9"
    else:
        raise AssertionError("read past its limit")


def test_loading_leaves_sys_path_as_it_found_it():
    root = _root("pkgbound_path")
    before = list(sys.path)
    _package(root)
    modelpkg.load(root, 3, HMAC, 40)
    assert sys.path == before
    try:
        modelpkg._import_model(root + "/package")  # no model module there: refused
    except modelpkg.ModelError:
        pass
    assert sys.path == before


def test_the_self_test_edges():
    # the all-zero row is run too: a model that fails only there is refused
    def bad_at_zero(x):
        return [0.5, 0.5] if any(x) else [2.0, -1.0]

    raises(modelpkg.ModelError, modelpkg._self_test, bad_at_zero, 8, None)
    # rows and known answers must pair up, either way round
    for known in ({"rows": [], "p1": [0.5]}, {"rows": [[1] * 8], "p1": []}):
        try:
            modelpkg._self_test(lambda x: [0.5, 0.5], 8, known)
        except modelpkg.ModelError as e:
            assert "differ in length" in str(e)
        else:
            raise AssertionError(known)
    # P(class 0) within -1e-6..1.000001, inclusive; the pair summing to 1 within 1e-4
    modelpkg._self_test(lambda x: [-1e-6, 1.0], 8, None)
    for p in ([-2e-6, 1.0], [-0.5, 1.5], [1.0], [0.5, 0.5, 0.0]):
        try:
            modelpkg._self_test(lambda x, p=p: p, 8, None)
        except modelpkg.ModelError as e:
            assert "not two probabilities" in str(e), (p, str(e))
        else:
            raise AssertionError(p)
    # a known answer off by exactly the tolerance passes (1e-4 - 0.0 is exactly 1e-4)
    modelpkg._self_test(lambda x: [1.0 - 1e-4, 1e-4], 8, {"rows": [[1] * 8], "p1": [0.0]})


def test_native_architecture_codes_are_micropythons():
    # MP_NATIVE_ARCH_* of py/persistentcode.h; sys.implementation._mpy carries it from bit 10
    assert modelpkg.ARCHS == {1: "x86", 2: "x64", 9: "xtensa", 10: "xtensawin",
                              11: "rv32imc", 12: "rv64imc"}
    mpy = getattr(sys.implementation, "_mpy", None)
    if mpy is not None:  # MicroPython: the unix port this runs on is one of them
        assert modelpkg.device_arch() in modelpkg.ARCHS.values()
        return
    for arch, name in modelpkg.ARCHS.items():  # CPython: an ESP32-S3's and the others'
        sys.implementation._mpy = (arch << 10) | (2 << 8) | 6  # arch, sub-version, 6
        try:
            assert modelpkg.device_arch() == name, arch
        finally:
            del sys.implementation._mpy


def test_a_counter_already_recorded_needs_no_flash_write():
    # the package the device has run already boots on a flash that refuses writes
    root = _root("pkgbound_counter")
    _package(root)
    modelpkg.load(root, 3, HMAC, 40)  # records counter 1

    def refuse(path, data):
        raise OSError(28)  # ENOSPC

    write = modelpkg.atomic.write
    modelpkg.atomic.write = refuse
    try:
        modelpkg.load(root, 3, HMAC, 40)
        _package(root, package_counter=2)
        raises(OSError, modelpkg.load, root, 3, HMAC, 40)  # a newer one must record it
    finally:
        modelpkg.atomic.write = write
