"""The host as a package: a wheel that installs a working `orthosis` outside the repository
(its dependencies declared, the firmware's modules shipped inside), and a host that never
imports the emulator."""

from __future__ import annotations

import ast
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


def test_the_host_never_imports_the_emulator():
    """Layers point one way: hil builds on host, the host stands alone."""
    offenders = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "host").rglob("*.py"))
                 if "hil" in _imports(p)]
    assert offenders == []
    # and at run time: the CLI, the flash tool and the clinic load no hil module
    code = ("import sys, host.cli, host.flash, host.clinic.server, host.cli_device; "
            "print([m for m in sys.modules if m == 'hil' or m.startswith('hil.')])")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]"


def test_dependencies_are_declared():
    """Every package the host imports at run time is a declared dependency."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    declared = {d.split(">")[0].split("=")[0].split("[")[0].strip().lower()
                for d in meta["project"]["dependencies"]}
    for need in ("numpy", "scikit-learn", "m2cgen", "pyserial", "bleak", "matplotlib",
                 "tqdm", "starlette", "uvicorn", "mpy-cross", "mpremote"):
        assert need in declared, need


def test_a_wheel_installs_a_working_orthosis(tmp_path):
    """`pip wheel .`, installed into a fresh venv (the third-party packages seen through
    this venv's site-packages, so nothing is downloaded), run from a folder outside the
    repository: --version, --help of every command, and a real `example` + `import`."""
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(wheels), str(ROOT)], check=True,
                   capture_output=True)
    (wheel,) = wheels.glob("orthosis-*.whl")
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("firmware/core/intent.py", "firmware/main.py", "host/mpshim/micropython.py",
                    "host/clinic/static/index.html", "host/clinic/static/clinic.js"):
        assert shipped in names, shipped
    assert not any(n.startswith(("tests/", "build/")) for n in names)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = next((venv / "lib").glob("python3*/site-packages"))
    (site / "dev-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    py = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                    "--no-deps", str(wheel)], check=True, capture_output=True)
    orthosis = venv / "bin" / "orthosis"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(orthosis), *args], cwd=elsewhere, capture_output=True,
                              text=True, timeout=300)

    v = run("--version")
    assert v.returncode == 0 and v.stdout.strip().startswith("orthosis "), v
    for cmd in ("import", "train", "evaluate", "report", "example", "provision", "status",
                "log", "record", "deploy", "clinic"):
        h = run(cmd, "--help")
        assert h.returncode == 0 and "usage: orthosis" in h.stdout, (cmd, h.stderr[-800:])
    where = run("-q", "status", "--port", "/nonexistent/tty")  # loads the firmware's link
    assert where.returncode == 6 and where.stderr.count("\n") == 1, where
    loaded = subprocess.run([str(py), "-c", "import host, core; print(host.__file__, "
                             "core.__file__)"], cwd=elsewhere, capture_output=True, text=True)
    assert str(ROOT) not in loaded.stdout  # the installed copy, not this checkout
    from host import data

    if data.DATA.is_dir():
        out = elsewhere / "s.session.csv"
        ex = run("example", str(data.DATA / "12345-1"), "--out", str(out))
        assert ex.returncode == 0, ex.stderr[-800:]
        imp = run("import", str(out))
        assert imp.returncode == 0 and "1 session(s) valid" in imp.stdout, imp
