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

    def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        return subprocess.run([str(orthosis), *args], cwd=elsewhere, capture_output=True,
                              text=True, timeout=300, env=env)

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
        _budgets_of_the_installed_host(run, out, elsewhere)


def _budgets_of_the_installed_host(run, session: Path, elsewhere: Path) -> None:
    """An installed host has no MicroPython source beside it: unless given a 32-bit build
    (ORTHO_MICROPYTHON=path) it measures budgets in the 64-bit wrapper, and says so in
    the manifest, silently under -q. Given one, its figures are the checkout's. (It once
    fell back with a message even under -q, and could not be given a build at all.)"""
    import json
    import os

    from codegen import unixport

    def budget(out: str, env: dict[str, str] | None = None) -> dict:
        res = run("-q", "train", str(session), "--out", out, env=env)
        assert res.returncode == 0 and res.stderr == "", res.stderr[-800:]
        return json.loads((elsewhere / out / "package" / "manifest.json").read_text())["budget"]

    env = {k: v for k, v in os.environ.items() if not k.startswith("ORTHO_MICROPYTHON")}
    # the dependencies' programs (mpy-cross, the wrapper): this venv's, as an install's own
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    wrapper = budget("m64", env)
    assert "upper bound" in wrapper["ram_note"], wrapper
    given = budget("m32", {**env, "ORTHO_MICROPYTHON": str(unixport.build())})
    assert "32-bit" in given["ram_note"], given
    here = subprocess.run([sys.executable, "-m", "host.cli", "-q", "train", str(session),
                           "--out", str(elsewhere / "mrepo")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=env)
    assert here.returncode == 0, here.stderr[-800:]
    repo = json.loads((elsewhere / "mrepo" / "package" / "manifest.json").read_text())["budget"]
    assert (given["ram_bytes"], given["alloc_per_call"]) == (repo["ram_bytes"],
                                                             repo["alloc_per_call"])
    assert wrapper["ram_bytes"] > repo["ram_bytes"]


def test_the_readmes_clinic_commands_leave_make_lint_clean(tmp_path, monkeypatch, split):
    """`orthosis clinic` started in a checkout: its files go to the user's data folder,
    not ./clinic, and a model package written inside the checkout anyway (--workdir
    clinic) is lint-clean: m2cgen's model.py is marked generated. It once wrote
    ./clinic/models/<session>/package/model.py, which failed `make lint` (B905, E501)."""
    from codegen.export import generate_source
    from host import cli, train
    from host.clinic.workflow import default_workdir

    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    assert cli.parser().parse_args(["clinic"]).workdir is None  # so: default_workdir()
    assert default_workdir() == tmp_path / ".local" / "share" / "orthosis" / "clinic"
    monkeypatch.setenv("XDG_DATA_HOME", "relative")  # not absolute: ignored, as XDG says
    assert default_workdir() == tmp_path / ".local" / "share" / "orthosis" / "clinic"
    model = train.train_forest(split.train, n_estimators=2, max_depth=4, seed=0)
    res = subprocess.run([str(ROOT / ".venv" / "bin" / "ruff"), "check", "--force-exclude",
                          "--stdin-filename", "clinic/models/s01/package/model.py", "-"],
                         input=generate_source(model), cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-400:]
