"""core.modelpkg, the model package's gate (issue 11), every refusal named: a compact forest
package built and signed here, then broken one field at a time. Under CPython and
MicroPython alike (issue 14: every branch of the package loader)."""
import hashlib
import json
import os
import sys

from fakeboard import FakeBoard, cfg, fresh, raises
from forest_cases import _write as _write_forest

from core import auth, faults, forest, modelpkg

KEY = bytes(range(32))
HMAC = auth.Hmac(KEY)
# one split: x[0] <= 100 -> P(class 1) 0.25, else 0.75
TREE = (0, 100, ("leaf", forest.SCALE // 4), ("leaf", 3 * forest.SCALE // 4))


def _manifest(size, digest, **changes):
    m = {
        "format": 2, "backend": "compact", "model_id": "case",
        "files": {"forest.bin": {"bytes": size, "sha256": digest}},
        "package_counter": 1, "n_features": 8, "classes": [0, 1], "open_index": 1,
        "device_id": FakeBoard.DEVICE_ID.hex(),  # signed for this device (R11-3)
        "features": {"emg_mode": 3, "rate_hz": 50, "channels": list(range(8)),
                     "envelope_window": 40},
        "l_open": 650, "l_close": 550, "median_window_s": 0.4,
        "self_test": {"rows": [[200, 0, 0, 0, 0, 0, 0, 0]], "p1": [0.75]},
    }
    for k, v in changes.items():
        if v is None:
            m.pop(k, None)
        else:
            m[k] = v
    return m


def _clear(folder):
    try:
        for f in os.listdir(folder):
            os.remove(folder + "/" + f)
        os.rmdir(folder)
    except OSError:
        pass


def _package(root, folder="package", raw=None, sign=HMAC, nf=8, **changes):
    """Write a signed package; returns its folder. raw: the manifest's bytes as given."""
    path = root + "/" + folder
    _clear(path)
    os.mkdir(path)
    _write_forest(path + "/forest.bin", [TREE], nf)
    with open(path + "/forest.bin", "rb") as f:
        data = f.read()
    if raw is None:
        raw = json.dumps(_manifest(len(data), hashlib.sha256(data).digest().hex(),
                                   **changes)).encode()
    with open(path + "/manifest.json", "wb") as f:
        f.write(raw)
    if sign is not None:
        with open(path + "/manifest.sig", "w") as f:
            f.write(modelpkg.signature(sign, raw) + "\n")
    return path


def _root(name):
    root = fresh(name)
    for d in ("package", "package.new", "package.old"):
        _clear(root + "/" + d)
    return root


def _refused(root, why, hmac=HMAC, emg_mode=3, envelope_window=40):
    try:
        modelpkg.load(root, emg_mode, hmac, envelope_window)
    except modelpkg.ModelError as e:
        assert why in str(e), (why, str(e))
        return
    raise AssertionError("loaded although: %s" % why)


def test_a_signed_compact_package_loads_and_records_its_counter():
    root = _root("pkgok")
    _package(root, package_counter=3)
    score, manifest = modelpkg.load(root, 3, HMAC, 40)
    assert manifest["model_id"] == "case" and manifest["package_counter"] == 3
    assert score([0] * 8) == [0.75, 0.25] and score([101] + [0] * 7) == [0.25, 0.75]
    assert score.permille([0] * 8) == 250
    with open(root + "/package.counter") as f:
        assert f.read() == "3"
    assert modelpkg.installed_counter(root) == 3
    modelpkg.load(root, 3, HMAC, 40)  # the same counter again: fine
    _package(root, package_counter=2)
    _refused(root, "rollback refused: package 2 is older than 3, already run")
    _package(root, package_counter=4, **{"features": {"emg_mode": 1, "rate_hz": 50,
                                                       "channels": list(range(8))}})
    score, _ = modelpkg.load(root, 1, HMAC, 40)  # mode 0x01: no envelope window asked
    assert modelpkg.installed_counter(root) == 4


def test_the_signature_is_checked_before_the_manifest_is_read():
    root = _root("pkgsig")
    _refused(root, "no model package")
    _package(root)
    _refused(root, "device not provisioned", hmac=None)
    _refused(root, "package signature invalid", hmac=auth.Hmac(bytes(32)))
    os.remove(root + "/package/manifest.sig")
    _refused(root, "no package signature (unsigned package)")
    _package(root, raw=b"{not json")
    _refused(root, "manifest unreadable")
    _package(root, raw=b"[2]")
    _refused(root, "manifest is not an object")
    p = _package(root)
    with open(p + "/manifest.json", "wb") as f:  # in chunks: the device's heap is small
        for _ in range(modelpkg.MANIFEST_MAX // 1024):
            f.write(b" " * 1024)
        f.write(b" ")
    _refused(root, "model package is %d bytes, more than %d" % (modelpkg.MANIFEST_MAX + 1,
                                                                modelpkg.MANIFEST_MAX))
    with open(root + "/package/manifest.sig", "w") as f:
        f.write("0" * 65)
    _package(root, sign=None)
    with open(root + "/package/manifest.sig", "w") as f:
        f.write("0" * 65)
    _refused(root, "package signature (unsigned package) is 65 bytes, more than 64")
    # the package MAC is not the link's: a manifest signed as a link message fails
    p = _package(root, sign=None)
    with open(p + "/manifest.json", "rb") as f:
        raw = f.read()
    with open(p + "/manifest.sig", "w") as f:
        f.write(HMAC.mac(raw).hex())
    _refused(root, "package signature invalid")
    assert modelpkg.signature(HMAC, b"") == HMAC.mac(b"orthosis package\x00").hex()


def test_format_backend_and_file_list_are_refused_one_by_one():
    root = _root("pkgfiles")
    for changes, why in (
        ({"format": 1}, "unknown package format 1"),
        ({"format": None}, "unknown package format None"),
        ({"backend": "onnx"}, "unknown model backend 'onnx'"),
        ({"backend": 5}, "unknown model backend 5"),
        ({"files": {}}, "manifest lists no forest.bin"),
        ({"files": ["forest.bin"]}, "manifest lists no forest.bin"),
        ({"package_counter": 0}, "package_counter 0 is not a positive integer"),
        ({"package_counter": "1"}, "package_counter '1' is not a positive integer"),
        ({"package_counter": True}, "package_counter True is not a positive integer"),
        ({"package_counter": None}, "package_counter None is not a positive integer"),
    ):
        _package(root, **changes)
        _refused(root, why)
    for name in ("../forest.bin", ".forest.bin", "model.py", "a" * 29 + ".bin", "", "a b.bin",
                 "forest.bin/"):
        p = _package(root)
        with open(p + "/manifest.json") as f:
            m = json.loads(f.read())
        m["files"][name] = {"bytes": 0, "sha256": ""}
        _package(root, raw=json.dumps(m).encode())
        _refused(root, "bad file entry")
    p = _package(root)
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    m["files"]["forest.bin"] = 7  # not a dict
    _package(root, raw=json.dumps(m).encode())
    _refused(root, "bad file entry 'forest.bin'")
    p = _package(root)
    with open(p + "/model.py", "w") as f:
        f.write("score = None\n")  # source beside the package: never what imports
    _refused(root, "unlisted file 'model.py' in the package")
    _package(root)
    with open(root + "/package/forest.bin", "ab") as f:
        f.write(b"\x00")
    _refused(root, "forest.bin fails its checksum")
    p = _package(root)
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    m["files"]["forest.bin"]["sha256"] = "00" * 32
    _package(root, raw=json.dumps(m).encode())
    _refused(root, "forest.bin fails its checksum")
    p = _package(root)
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    m["files"]["extra.bin"] = {"bytes": 0, "sha256": ""}
    _package(root, raw=json.dumps(m).encode())
    _refused(root, "missing extra.bin")


def test_valid_names_are_plain_short_and_loadable():
    assert modelpkg.valid_name("forest.bin") and modelpkg.valid_name("model.mpy")
    assert modelpkg.valid_name("a" * 28 + ".bin")  # 32 characters
    assert not modelpkg.valid_name("a" * 29 + ".bin")
    for bad in ("", ".bin", "x.py", "x.bin.py", "x/y.bin", "x\\y.bin", 5, None, "é.bin"):
        assert not modelpkg.valid_name(bad), bad


def test_the_feature_spec_and_thresholds_are_the_devices():
    root = _root("pkgspec")
    spec = {"emg_mode": 3, "rate_hz": 50, "channels": list(range(8)), "envelope_window": 40}

    def with_spec(**kw):
        s = dict(spec)
        s.update(kw)
        return s

    for changes, why in (
        ({"features": None}, "manifest has no feature spec"),
        ({"features": [3]}, "manifest has no feature spec"),
        ({"features": with_spec(emg_mode=1)}, "model wants EMG mode 1, device runs 3"),
        ({"features": with_spec(rate_hz=200)}, "model wants 200 Hz frames, device makes 50"),
        ({"features": with_spec(channels=[1, 0, 2, 3, 4, 5, 6, 7])},
         "model wants channel order [1, 0, 2, 3, 4, 5, 6, 7]"),
        ({"n_features": 9}, "model wants 9 features, device makes 8"),
        ({"features": with_spec(envelope_window=20)},
         "model wants a 20-sample envelope, device uses 40"),
        ({"classes": [1, 0]}, "model classes [1, 0] / open_index 1"),
        ({"open_index": 2}, "model classes [0, 1] / open_index 2"),
        ({"l_open": 1001}, "l_open 1001 is not permille 0..1000"),
        ({"l_open": -1}, "l_open -1 is not permille 0..1000"),
        ({"l_close": 0.5}, "l_close 0.5 is not permille 0..1000"),
        ({"l_close": None}, "l_close None is not permille 0..1000"),
        ({"median_window_s": 0}, "median_window_s 0 out of range"),
        ({"median_window_s": 10.5}, "median_window_s 10.5 out of range"),
        ({"median_window_s": "0.5"}, "median_window_s '0.5' out of range"),
        ({"self_test": {"rows": 5}}, "manifest field of the wrong type"),
        ({"self_test": {"rows": [[0] * 8], "p1": []}},
         "manifest self_test rows and p1 differ in length"),
        ({"self_test": {"rows": [[0] * 8], "p1": [0.5]}},
         "model self-test gave 0.25 for a known 0.5"),
    ):
        _package(root, **changes)
        _refused(root, why)
    for ok in ({"l_open": 0, "l_close": 1000, "median_window_s": 10},
               {"median_window_s": 0.02, "self_test": None},
               {"self_test": {"rows": [[0] * 8], "p1": [0.25 + 0.9e-4]}}):
        _package(root, **ok)
        modelpkg.load(root, 3, HMAC, 40)
    _package(root, **{"self_test": {"rows": [[0] * 8], "p1": [0.25 + 1.1e-4]}})
    _refused(root, "for a known")
    _package(root, nf=4)  # a forest of 4 features under a manifest of 8
    _refused(root, "forest has 4 features, manifest 8")
    p = _package(root)
    with open(p + "/forest.bin", "rb") as f:
        data = bytearray(f.read())
    data[0:4] = b"XXXX"
    with open(p + "/manifest.json") as f:
        m = json.loads(f.read())
    with open(p + "/forest.bin", "wb") as f:
        f.write(data)
    m["files"]["forest.bin"]["sha256"] = hashlib.sha256(data).digest().hex()
    _package(root, raw=json.dumps(m).encode())
    with open(p + "/forest.bin", "wb") as f:
        f.write(data)
    _refused(root, "forest refused")


def test_the_self_test_needs_two_probabilities():
    def three(x):
        return [0.5, 0.5, 0.0]

    def over(x):
        return [1.5, -0.5]

    def unbalanced(x):
        return [0.5, 0.6]

    def boom(x):
        raise MemoryError("no heap")

    for fn, why in ((three, "not two probabilities"), (over, "not two probabilities"),
                    (unbalanced, "not two probabilities"), (boom, "model self-test failed")):
        raises(modelpkg.ModelError, modelpkg._self_test, fn, 8, None)
        try:
            modelpkg._self_test(fn, 8, None)
        except modelpkg.ModelError as e:
            assert why in str(e), (why, str(e))
    modelpkg._self_test(lambda x: [1.0, 0.0], 8, None)
    modelpkg._self_test(lambda x: [0.0, 1.0], 8, {"rows": None, "p1": None})
    modelpkg._self_test(lambda x: [1.000001, -0.000001], 8, None)  # float rounding inside


def test_code_backends_refuse_what_cannot_run_here():
    root = _root("pkgcode")
    p = _package(root)
    data = b"\x4d\x06junk"  # an .mpy header and garbage: no module in it
    with open(p + "/model.mpy", "wb") as f:
        f.write(data)
    digest = hashlib.sha256(data).digest().hex()
    files = {"model.mpy": {"bytes": len(data), "sha256": digest}}
    os.remove(p + "/forest.bin")
    for backend in ("m2cgen", "native"):
        with open(p + "/manifest.json", "wb") as f:
            f.write(json.dumps(_manifest(0, "", backend=backend, files=files,
                                         native={"arch": modelpkg.device_arch()})).encode())
        with open(p + "/manifest.json", "rb") as f:
            raw = f.read()
        with open(p + "/manifest.sig", "w") as f:
            f.write(modelpkg.signature(HMAC, raw))
        _refused(root, "model import failed")
    with open(p + "/manifest.json", "wb") as f:
        f.write(json.dumps(_manifest(0, "", backend="native", files=files,
                                     native={"arch": "no-such-cpu"})).encode())
    with open(p + "/manifest.json", "rb") as f:
        raw = f.read()
    with open(p + "/manifest.sig", "w") as f:
        f.write(modelpkg.signature(HMAC, raw))
    _refused(root, "model is native code for 'no-such-cpu', this device runs %r" % (
        modelpkg.device_arch(),))
    mpy = getattr(sys.implementation, "_mpy", None)
    assert modelpkg.device_arch() == (None if mpy is None else modelpkg.ARCHS.get(mpy >> 10))


class _Module:
    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)


def test_imported_models_need_their_functions():
    real = modelpkg._import_model
    try:
        modelpkg._import_model = lambda folder: _Module()
        raises(modelpkg.ModelError, modelpkg._import_m2cgen, "x")
        raises(modelpkg.ModelError, modelpkg._import_native, "x",
               {"native": {"arch": modelpkg.device_arch()}})
        modelpkg._import_model = lambda folder: _Module(score=lambda x: [0.1, 0.9])
        assert modelpkg._import_m2cgen("x")([0]) == [0.1, 0.9]
        raises(modelpkg.ModelError, modelpkg._import_native, "x",
               {"native": {"arch": modelpkg.device_arch()}})
        modelpkg._import_model = lambda folder: _Module(score=lambda x: [0.1, 0.9],
                                                        permille=lambda x: 900)
        n = modelpkg._import_native("x", {"native": {"arch": modelpkg.device_arch()}})
        assert n([0]) == [0.1, 0.9] and n.permille([0]) == 900
        raises(modelpkg.ModelError, modelpkg._import_native, "x", {"native": {"arch": "z80"}})
    finally:
        modelpkg._import_model = real


def test_a_package_signed_for_another_device_is_refused():
    """REVIEW11 R11-3: one clinic key, many devices; the manifest names its device."""
    root = _root("pkgdevice")
    me = FakeBoard.DEVICE_ID.hex()
    _package(root, device_id="e0e0e0e0e0e00002")
    try:
        modelpkg.load(root, 3, HMAC, 40, device_id=me)
        raise AssertionError("another device's package loaded")
    except modelpkg.ModelError as e:
        assert "package is for device 'e0e0e0e0e0e00002', this is " + me in str(e), str(e)
    _package(root, device_id=None)  # a package for no device in particular: refused too
    raises(modelpkg.ModelError, modelpkg.load, root, 3, HMAC, 40, me)
    assert modelpkg.load(root, 3, HMAC, 40)[1].get("device_id") is None  # a host tool
    _package(root, "package.new", package_counter=2, device_id="e0e0e0e0e0e00002")
    raises(modelpkg.ModelError, modelpkg.commit, root, HMAC, me)
    assert modelpkg._exists(root + "/package.new")  # commit changes nothing
    _package(root, "package.new", package_counter=2)
    assert modelpkg.commit(root, HMAC, me)["device_id"] == me


def test_the_counter_file_written_by_hand_is_refused():
    root = _root("pkgcounter")
    assert modelpkg.installed_counter(root) == 0
    with open(root + "/package.counter", "w") as f:
        f.write("seven")
    raises(modelpkg.ModelError, modelpkg.installed_counter, root)
    os.remove(root + "/package.counter")


def test_commit_swaps_in_a_verified_update_and_recovers_a_cut_one():
    root = _root("pkgcommit")
    _package(root, package_counter=1)
    _package(root, "package.new", package_counter=2, model_id="two")
    m = modelpkg.commit(root, HMAC)
    assert m["model_id"] == "two"
    assert modelpkg.current_folder(root) == root + "/package"
    assert not modelpkg._exists(root + "/package.new")
    assert not modelpkg._exists(root + "/package.old")
    assert modelpkg.load(root, 3, HMAC, 40)[1]["model_id"] == "two"
    # an unsigned update changes nothing
    _package(root, "package.new", sign=None, package_counter=3, model_id="three")
    raises(modelpkg.ModelError, modelpkg.commit, root, HMAC)
    assert modelpkg.load(root, 3, HMAC, 40)[1]["model_id"] == "two"
    # an older one neither
    _package(root, "package.new", package_counter=1, model_id="old")
    raises(modelpkg.ModelError, modelpkg.commit, root, HMAC)
    assert modelpkg.load(root, 3, HMAC, 40)[1]["model_id"] == "two"
    # cut between the two renames: only package.old/ holds a manifest
    os.rename(root + "/package", root + "/package.old")
    os.mkdir(root + "/package")  # an empty folder the swap had not filled yet
    assert modelpkg.current_folder(root) == root + "/package.old"
    assert modelpkg.load(root, 3, HMAC, 40)[1]["model_id"] == "two"
    modelpkg.recover(root)
    assert modelpkg.current_folder(root) == root + "/package"
    assert not modelpkg._exists(root + "/package.old")
    modelpkg.recover(root)  # nothing to do: nothing changes
    assert modelpkg.load(root, 3, HMAC, 40)[1]["model_id"] == "two"
    # first install: no package/ yet
    root2 = _root("pkgfirst")
    _package(root2, "package.new", package_counter=1)
    modelpkg.commit(root2, HMAC)
    assert modelpkg.load(root2, 3, HMAC, 40)[1]["package_counter"] == 1
    assert modelpkg.current_folder(_root("pkgnone")) == _root("pkgnone") + "/package"
    modelpkg._rmtree(root2 + "/nothing-here")  # a folder that is not there: no error


def test_the_app_runs_a_signed_package_and_drops_the_loader_after():
    from core.app import MODE_EMG, App

    root = _root("pkgapp")
    with open(root + "/secret.bin", "wb") as f:
        f.write(KEY)
    _package(root)
    was = sys.modules.pop("core.modelpkg", None)
    try:
        b = FakeBoard(root)
        app = App(b, cfg(mode="emg"))
        assert "core.modelpkg" not in sys.modules  # imported for the load, then dropped
    finally:
        if was is not None:
            sys.modules["core.modelpkg"] = was
    assert app.mode == MODE_EMG and app.intent is not None and not app.info & faults.MODEL
    assert app.model == "case"
    assert app.manifest == {"model_id": "case", "format": 2, "l_open": 650, "l_close": 550,
                            "median_window_s": 0.4, "n_estimators": None}
    th = app.intent.thresholds
    assert (th.l_open, th.l_close, app.intent.filter.size) == (650, 550, 20)
    assert b.logged("loaded case L_O=650 L_C=550 window=20")
    app.seclog.flush()
    with open(root + "/security.log") as f:
        assert "accepted case" in f.read()
    # the same package under another key: refused, button only, logged in both logs
    with open(root + "/secret.bin", "wb") as f:
        f.write(bytes(32))
    b2 = FakeBoard(root)
    app2 = App(b2, cfg(mode="emg"))
    assert app2.intent is None and app2.info & faults.MODEL and app2.mode != MODE_EMG
    assert b2.logged("package signature invalid")


def test_a_forest_that_cannot_be_loaded_is_refused_with_its_error():
    root = _root("pkgforestmem")
    _package(root)
    real = forest.load

    def no_memory(path, fast=True):
        raise MemoryError("forest")

    forest.load = no_memory
    try:
        _refused(root, "forest load failed: MemoryError")
    finally:
        forest.load = real
