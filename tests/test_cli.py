"""The `orthosis` command line end to end: import, train, evaluate, report; --help
everywhere; exit codes; malformed input named by file and line with nothing written."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from host import cli
from host import datasets as ds

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MYO = DATA / "myo-readings"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict[str, Path]:
    """example -> import -> train -> evaluate -> report, once for the module."""
    d = tmp_path_factory.mktemp("cli")
    w = {"dir": d, "proto": d / "proto.session.csv", "proto2": d / "proto2.session.csv",
         "sessions": d / "sessions", "model": d / "model", "evals": d / "evals",
         "report": d / "report"}
    steps = [
        ["-q", "example", MYO / "12345-1", "--out", w["proto"]],
        ["-q", "example", MYO / "12345-2", "--out", w["proto2"], "--repeats", "3"],
        ["-q", "import", MYO / "12345-2", w["proto"], "--out", w["sessions"]],
        ["-q", "train", w["sessions"] / "12345-1-protocol.session.csv", "--out", w["model"]],
        ["-q", "evaluate", w["model"], w["proto2"], w["sessions"] / "12345-2.session.csv",
         "--out", w["evals"], "--json"],
        ["-q", "report", w["evals"], "--out", w["report"]],
    ]
    w["stdout"] = []
    for argv in steps:
        import contextlib
        import io
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = cli.main([str(a) for a in argv])
        assert code == 0, (argv, buf.getvalue())
        w["stdout"].append(buf.getvalue())
    return w


def test_every_subcommand_has_help(capsys) -> None:
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "exit codes:" in out
    for sub in ("import", "train", "evaluate", "report", "example"):
        code, out, _ = run(capsys, sub, "--help")
        assert code == 0, sub
        assert out.startswith(f"usage: orthosis {sub}"), out[:80]
        assert "exit codes:" in out


def test_usage_errors_exit_2(capsys) -> None:
    assert run(capsys, "train")[0] == cli.EXIT_USAGE
    assert run(capsys, "frobnicate")[0] == cli.EXIT_USAGE
    assert run(capsys, "train", "x", "--out", "y", "--profile", "z80")[0] == cli.EXIT_USAGE


def test_console_script_is_declared() -> None:
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert re.search(r'^\[project\.scripts\]\northosis = "host\.cli:main"$', text, re.M)


def test_import_writes_sessions_in_the_project_format(work) -> None:
    files = sorted(p.name for p in work["sessions"].iterdir())
    assert files == ["12345-1-protocol.session.csv", "12345-2.session.csv"]
    head = (work["sessions"] / "12345-2.session.csv").read_text().splitlines()[:12]
    assert head[0] == "# orthosis-session 1" and '# subject: "12345"' in head


def test_train_writes_package_and_report_with_the_chosen_thresholds(work) -> None:
    m = work["model"]
    rep = json.loads((m / "report.json").read_text())
    manifest = json.loads((m / "package" / "manifest.json").read_text())
    th = rep["thresholds"]
    assert manifest["l_open"] == th["l_open_permille"] and manifest["l_close"] == \
        th["l_close_permille"]
    assert th["l_open_source"] == th["l_close_source"] == "cross-validation"
    assert th["chosen"]["sustained_spurious"] == 0
    assert len(th["grid"]) > 50  # how the score moved over the grid
    assert rep["sessions"][0]["labelling"] == "table1"
    assert rep["cv"]["cycles"] == 4  # the protocol twice: two open and two close cycles
    f = rep["forest"]
    lim = rep["limits"]
    assert f["n_estimators"] <= lim["trees"] and f["max_depth"] <= lim["depth"] and \
        f["n_nodes"] <= lim["nodes"]
    sp = manifest["features"]
    assert sp["emg_mode"] == ds.EMG_MODE_RAW and sp["kind"] == "td"
    assert sp["n_features"] == manifest["n_features"] == 32
    assert sp["window"] in (16, 24, 40) and sp["step"] in (4, 8)  # chosen by CV
    stages = {r["stage"] for r in rep["search"]}
    assert stages == {"features", "forest", "filter"}
    assert len(manifest["donning_reference"]) == 3  # rest, open, close means
    assert (m / "package" / "model.mpy").exists() or (m / "package" / "forest.bin").exists()
    md = (m / "report.md").read_text()
    assert f"L_O = {th['l_open']:.3f}" in md and "| L_O \\ L_C |" in md
    for png in ("grid.png", "cv-1.png"):
        assert (m / png).read_bytes()[:4] == b"\x89PNG"


def test_evaluate_and_report(work) -> None:
    out = json.loads(work["stdout"][4])  # --json: nothing else on stdout
    js = out["evaluations"]
    assert [j["name"] for j in js] == ["12345-2-protocol", "12345-2"]
    pooled = out["pooled"]  # per file and over both, by the one metric code
    assert pooled["n_events"] == sum(j["metrics"]["n_events"] for j in js)
    assert pooled["n_correct"] == sum(j["metrics"]["n_correct"] for j in js)
    assert pooled["n_frames"] == sum(j["metrics"]["n_frames"] for j in js)
    assert json.loads((work["evals"] / "pooled.json").read_text()) == pooled
    assert [j["with_device"] for j in js] == [True, False]
    for j in js:
        m = j["metrics"]
        assert 0 <= m["accuracy"] <= 1 and m["n_events"] > 0
        assert len(m["events"]) == m["n_events"]
    assert (work["evals"] / "12345-2" / "trace.npz").exists()
    table = (work["report"] / "table2.md").read_text().splitlines()
    assert len(table) == 3 and table[2].startswith("| 12345 | ")
    assert "N/A" not in table[2]  # both conditions present
    for name in ("12345-2-protocol", "12345-2"):
        assert (work["report"] / f"{name}.png").read_bytes()[:4] == b"\x89PNG"


def test_threshold_override_and_force(work, capsys) -> None:
    m = work["model"]
    code, _, err = run(capsys, "-q", "train", work["proto"], "--out", m)
    assert code == cli.EXIT_OUTPUT and "already exists" in err
    code, out, _ = run(capsys, "-q", "train", work["proto"], "--out", m, "--force",
                       "--l-open", "0.72", "--l-close", "0.5", "--trees", "4")
    assert code == 0, out
    manifest = json.loads((m / "package" / "manifest.json").read_text())
    assert (manifest["l_open"], manifest["l_close"]) == (720, 500)
    assert manifest["n_estimators"] == 4
    rep = json.loads((m / "report.json").read_text())
    assert rep["thresholds"]["l_open_source"] == "override" and len(rep["thresholds"]["grid"]) == 1
    assert not [p for p in m.parent.iterdir() if p.name.startswith(".model")]  # no leftovers
    code, out, _ = run(capsys, "-q", "evaluate", m, work["proto2"], "--l-open", "0.9")
    assert code == 0 and "L_O=0.90 L_C=0.50" in out


def test_refusals_exit_4_with_the_reason(work, capsys, tmp_path) -> None:
    code, _, err = run(capsys, "train", work["proto"], "--out", tmp_path / "m", "--trees", "500")
    assert code == cli.EXIT_REFUSED and "exceeds the esp32s3 profile's limits" in err
    code, _, err = run(capsys, "train", work["proto"], "--out", tmp_path / "m", "--l-open", "7")
    assert code == cli.EXIT_REFUSED and "fraction in 0..1" in err
    # a single class: the rest file alone
    code, _, err = run(capsys, "train", MYO / "12345-1" / "0.txt", "--out", tmp_path / "m")
    assert code == cli.EXIT_REFUSED and "single class: only close" in err
    # one cycle: the first 9 s of the protocol session (relax, then one open/close)
    lines = work["proto"].read_text().splitlines(keepends=True)
    head = [ln for ln in lines if ln.startswith(("#", "t_s"))]
    one = tmp_path / "one.session.csv"
    one.write_text("".join(head + lines[len(head):len(head) + 200 * 16]))
    code, _, err = run(capsys, "train", one, "--out", tmp_path / "m")
    assert code == cli.EXIT_REFUSED and "1 open/close cycle" in err and "at least 2" in err
    assert not (tmp_path / "m").exists()


def _bad_session(tmp_path: Path, work: dict, kind: str) -> tuple[Path, int]:
    lines = work["proto"].read_text().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if ln.startswith("t_s")) + 400  # a data row
    row = lines[k].rstrip("\n").split(",")
    if kind == "columns":
        lines[k] = ",".join(row[:-1]) + "\n"
    elif kind == "non-numeric":
        row[3] = "1e"
        lines[k] = ",".join(row) + "\n"
    elif kind == "time":
        row[0] = "0.000001"
        lines[k] = ",".join(row) + "\n"
    elif kind == "label":
        row[9] = "squeeze"
        lines[k] = ",".join(row) + "\n"
    elif kind == "empty":
        lines, k = [], 0
    p = tmp_path / f"bad-{kind}.session.csv"
    p.write_text("".join(lines))
    return p, k + 1


@pytest.mark.parametrize("kind", ["columns", "non-numeric", "time", "label", "empty"])
@pytest.mark.parametrize("command", ["import", "train"])
def test_malformed_session_exit_3_names_file_and_line_writes_nothing(
        work, capsys, tmp_path, kind, command) -> None:
    bad, line = _bad_session(tmp_path, work, kind)
    out = tmp_path / "out"
    code, stdout, err = run(capsys, command, work["proto2"], bad, "--out", out)
    assert code == cli.EXIT_INPUT, (stdout, err)
    assert re.search(rf"{re.escape(str(bad))}:{line}: ", err), err
    assert err.count("\n") == 1  # one clear message, no traceback
    assert not out.exists()


def _bad_public(tmp_path: Path, kind: str) -> tuple[Path, int]:
    if kind.startswith("myo"):
        lines = (MYO / "12345-1" / "2.txt").read_text().splitlines(keepends=True)[:3000]
        if kind == "myo-columns":
            lines[99] = "1,2,3\n"
        elif kind == "myo-label":
            lines[99] = "1,2,3,4,5,6,7,8,5\n"
        p = tmp_path / "2.txt"
        p.write_text("".join(lines))
        return p, 100
    cols = ",gt,time_elapsed,current_time,current_task," + ",".join(ds.ROAM_EMG_COLUMNS)
    rows = [cols] + [f"{i},{(i // 100) % 3},{i / 50:.3f},0,t," + ",".join(["100"] * 8)
                     for i in range(400)]
    if kind == "roam-time":
        rows[50] = "49,0,0.100,0,t," + ",".join(["100"] * 8)
    elif kind == "roam-non-numeric":
        rows[50] = "49,0,0.98,0,t," + ",".join(["1x0"] * 8)
    p = tmp_path / "roam.csv"
    p.write_text("\n".join(rows) + "\n")
    return p, 51


@pytest.mark.parametrize("kind", ["myo-columns", "myo-label", "roam-time", "roam-non-numeric"])
def test_malformed_public_formats_exit_3(capsys, tmp_path, kind) -> None:
    bad, line = _bad_public(tmp_path, kind)
    out = tmp_path / "out"
    code, _, err = run(capsys, "import", bad, "--out", out)
    assert code == cli.EXIT_INPUT
    assert re.search(rf"{re.escape(str(bad))}:{line}: ", err), err
    assert not out.exists()


def test_import_without_out_only_validates(capsys) -> None:
    code, out, _ = run(capsys, "-q", "import", MYO / "45612-3")
    assert code == 0 and "nothing written" in out and "45612-3: subject 45612" in out


def test_missing_input_and_missing_model(capsys, tmp_path) -> None:
    code, _, err = run(capsys, "import", tmp_path / "nope.csv")
    assert code == cli.EXIT_INPUT and "no such file" in err
    code, _, err = run(capsys, "evaluate", tmp_path, MYO / "12345-1")
    assert code == cli.EXIT_INPUT and "no model package" in err


def _chatemg_with_gaps(path: Path, frames: int = 3000, every: int = 55) -> tuple[int, float]:
    """Mode 0x01 frames at 50 Hz, each logged on two 100 Hz rows (ChatEMG), with one frame
    in ``every`` lost: returns (frames kept, seconds spanned)."""
    rng = np.random.default_rng(0)
    cols = ",gt,time_elapsed,current_time,current_task," + ",".join(ds.ROAM_EMG_COLUMNS)
    rows, kept, row, t_last = [cols], 0, 0, 0.0
    for k in range(frames):
        if k % every == every - 1:
            continue  # a dropped frame
        kept += 1
        emg = ",".join(str(v) for v in rng.integers(50, 900, 8))
        gt = 1 if (k // 250) % 2 else 0
        for r in range(2):
            t_last = k * 0.02 + r * 0.01
            rows.append(f"{row},{gt},{t_last:.4f},0,t,{emg}")
            row += 1
    path.write_text("\n".join(rows) + "\n")
    return kept, (frames - 1) * 0.02 + 0.02


def test_import_reports_rate_mode_folded_rows_and_the_span(capsys, tmp_path) -> None:
    p = tmp_path / "p1.csv"
    kept, span = _chatemg_with_gaps(p)
    code, out, _ = run(capsys, "import", p)
    assert code == 0
    assert f"{kept} rows ({kept} repeated rows folded)" in out
    assert "EMG mode 0x01 (envelope)" in out
    assert f"{span:.1f} s" in out  # the time the frames span, not rows / nominal rate
    assert "50.0 Hz typical step" in out and f"{kept / span:.1f} Hz mean" in out
    code, out, _ = run(capsys, "import", MYO / "12345-1")
    assert "EMG mode 0x03 (raw) at 200.0 Hz" in out and "folded" not in out
    assert "mean" not in out  # no gaps: one rate


def test_evaluate_a_file_without_any_label_change(work, capsys) -> None:
    """The rest file alone: no event at all; this raised IndexError in event scoring."""
    code, out, err = run(capsys, "-q", "evaluate", work["model"], MYO / "12345-2" / "0.txt")
    assert code == 0, err
    assert "correct events 0/0" in out and "median latency n/a" in out


def test_cut_and_drop_rounds_for_leave_one_round_out(work, capsys, tmp_path) -> None:
    m = tmp_path / "m"
    code, out, err = run(capsys, "-q", "train", work["proto"], work["proto2"], "--out", m,
                         "--drop", "cycles:3", "--trees", "8", "--window", "24", "--step",
                         "4")
    assert code == 0, err
    rep = json.loads((m / "report.json").read_text())
    assert [s["name"] for s in rep["sessions"]] == ["12345-1-protocol[-cycles:3]",
                                                    "12345-2-protocol[-cycles:3]"]
    code, out, err = run(capsys, "-q", "evaluate", m, work["proto2"], "--cut", "cycles:3",
                         "--json")
    assert code == 0, err
    (one,) = json.loads(out)["evaluations"]
    assert one["name"] == "12345-2-protocol[cycles:3]" and one["metrics"]["n_events"] == 2
    code, out, err = run(capsys, "-q", "evaluate", m, work["proto2"], "--cut", "50%:",
                         "--cut", ":60")
    assert code == 0, err
    assert "12345-2-protocol[50%:][:60]" in out and "pooled over 1 file(s)" in out
    code, _, err = run(capsys, "evaluate", m, work["proto2"], "--cut", "cycles:99")
    assert code == cli.EXIT_REFUSED and "has 6 cycles" in err
    code, _, err = run(capsys, "evaluate", m, work["proto2"], "--cut", "9:3")
    assert code == cli.EXIT_REFUSED and "end must come after" in err
