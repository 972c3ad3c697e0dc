"""The short version of `make fuzz` (tests/fuzz), and proof that it can fail: with the
MAC check or the replay guard taken out of the firmware, the link fuzzer finds it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import frames
from tests.fuzz import __main__ as fuzz
from tests.fuzz import host
from tests.mpcases import ROOT

SHORT = 2000  # inputs per target here; `make fuzz` runs 1e6


@pytest.mark.parametrize("target", fuzz.DEVICE + host.TARGETS)
def test_fuzz_target_short(target: str) -> None:
    n = max(1, SHORT // fuzz.SHARE.get(target, 1))
    rc, out = fuzz.run(target, n, seed=12345)
    assert rc == 0, out
    assert out.startswith(f"FUZZ {target} n={n} "), out


def _mutant(module: str, old: str, new: str, target: str, n: int) -> str:
    """Run a device fuzz target under CPython with one firmware line changed."""

    script = textwrap.dedent(f"""
        import sys, types
        sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / "tests/mp")!r}, {str(ROOT / "tests/fuzz")!r}]
        from host import firmware  # the firmware and the micropython shim on the path
        import core
        path = {str(ROOT / "firmware/core" / (module + ".py"))!r}
        src = open(path).read()
        assert src.count({old!r}) == 1, "the line to break is not in {module}.py"
        mod = types.ModuleType("core.{module}")
        mod.__file__ = path
        sys.modules["core.{module}"] = mod
        setattr(core, {module!r}, mod)
        exec(compile(src.replace({old!r}, {new!r}), path, "exec"), mod.__dict__)
        import device
        sys.exit(device.run({target!r}, {n}, 1))
    """)
    env = dict(os.environ, ORTHO_TMP=str(ROOT / "build" / "fuzz-mutant"))
    os.makedirs(env["ORTHO_TMP"], exist_ok=True)
    if target in fuzz.SEEDED:
        from tests.fuzz import seeds

        env["FUZZ_SEEDS"] = str(seeds.make(ROOT / "build" / "fuzz-mutant" / "seeds"))
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    return proc.stdout + proc.stderr


def test_link_fuzz_passes_on_the_firmware_as_it_is_under_cpython() -> None:
    out = _mutant("auth", "return d == 0", "return d == 0", "link", 500)
    assert out.startswith("FUZZ link n=500"), out


@pytest.mark.parametrize(("module", "old", "new", "what"), [
    ("auth", "return d == 0", "return True", "forged"),
    ("link", "if counter <= self.last:", "if False:", "replayed"),
    ("link", "elif typ in PRIVATE and not self.authed:", "elif False:", "health data"),
    ("link", "if (typ == PROVISION or typ == REPL) and not self.usb:", "if False:",
     "changed the device"),  # a genuine PROVISION over BLE taken (R11-5)
    ("service", "        if ln.authed:", "        if True:", "BLE host"),  # INFO (R11-6)
])
def test_link_fuzz_finds_a_disabled_check(module: str, old: str, new: str, what: str) -> None:
    out = _mutant(module, old, new, "link", 2000)
    assert out.startswith("FAIL link"), out
    assert what in out, out


def test_package_fuzz_passes_on_the_firmware_as_it_is_under_cpython() -> None:
    out = _mutant("modelpkg", "if c < floor:", "if c < floor:", "package", 300)
    assert out.startswith("FUZZ package n=300"), out


@pytest.mark.parametrize(("old", "new", "what"), [
    ("if not auth.equal(signature(hmac, raw).encode(), sig.strip()):", "if False:",
     "changed without the key"),
    ("if c < floor:", "if False:", "rollback"),
    ("            raise ModelError(\"unlisted file %r in the package\" % (name,))",
     "            pass", "unlisted file loaded"),
])
def test_package_fuzz_finds_a_disabled_check(old: str, new: str, what: str) -> None:
    out = _mutant("modelpkg", old, new, "package", 300)
    assert out.startswith("FAIL package"), out
    assert what in out, out


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=1, max_size=frames.MAX_BODY))
def test_frame_corruption_is_detected(body: bytes) -> None:
    out = bytearray(frames.MAX_WIRE + 1)
    w = frames.encode(body, len(body), out)
    wire = bytearray(out[:w])
    wire[len(wire) // 2] ^= 0x5A  # one corrupted byte in the middle
    dec = frames.Decoder()
    results = [dec.feed(b) for b in wire]
    assert max(results) < 0  # CRC-16 catches every single-byte error
    assert dec.bad >= 1
