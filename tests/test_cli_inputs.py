"""Hostile and broken input files at the CLI: every one exits 3 (malformed input) with the
file and line, nothing hangs, and no output path can replace an input."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

import pytest

from host import cli

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "myo-readings"
ROAM_HEADER = ",gt,time_elapsed,current_time,current_task," + ",".join(
    f"emg{i}" for i in range(8))


def _gesture(tmp: Path, lines: list[str]) -> Path:
    folder = tmp / "12345-1"
    folder.mkdir(exist_ok=True)
    p = folder / "2.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def _exit3(capsys, path: Path, line: int, *argv: str) -> str:
    assert cli.main(["import", str(path), *argv]) == cli.EXIT_INPUT
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert f"{path}:{line}:" in err, err
    return err


def test_a_huge_integer_in_an_emg_cell_is_malformed_input(tmp_path, capsys) -> None:
    p = _gesture(tmp_path, ["1,2,3,4,5,6,7,8,0", "1,2,3," + "9" * 30 + ",5,6,7,8,0"])
    _exit3(capsys, p, 2)
    roam = tmp_path / "r.csv"
    rows = [f"{i},0,{2 + 0.02 * i},0,None,1,2,3,4,5,6,7,8" for i in range(3)]
    rows[2] = rows[2].replace(",8", "," + "9" * 25)
    roam.write_text("\n".join([ROAM_HEADER, *rows]) + "\n")
    _exit3(capsys, roam, 4)
    session = tmp_path / "s.session.csv"
    text = (DATA / "12345-1" / "2.txt").read_text().splitlines()[:30]
    g = _gesture(tmp_path, text)
    assert cli.main(["import", str(g), "--out", str(tmp_path / "out")]) == 0
    capsys.readouterr()
    written = next((tmp_path / "out").glob("*.session.csv"))
    lines = written.read_text().split("\n")
    header = next(i for i, ln in enumerate(lines) if ln.startswith("t_s,"))
    cells = lines[header + 3].split(",")
    cells[4] = "9" * 30
    lines[header + 3] = ",".join(cells)
    session.write_text("\n".join(lines))
    _exit3(capsys, session, header + 4)


def test_text_that_is_not_utf8_is_malformed_input(tmp_path, capsys) -> None:
    p = _gesture(tmp_path, ["1,2,3,4,5,6,7,8,0", "1,2,3,4,5,6,7,8,0"])
    p.write_bytes(p.read_bytes() + b"1,2,\xff\xfe,4,5,6,7,8,0\n")
    err = _exit3(capsys, p, 3)
    assert "UTF-8" in err
    roam = tmp_path / "r.csv"
    roam.write_bytes((ROAM_HEADER + "\n0,0,2.0,0,caf\xe9,1,2,3,4,5,6,7,8\n").encode("latin-1"))
    _exit3(capsys, roam, 2)


def test_a_pipe_as_input_is_refused_without_blocking(tmp_path, capsys) -> None:
    fifo = tmp_path / "x.session.csv"
    os.mkfifo(fifo)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(cli.main(["import", str(fifo)])),
                         daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # unblock the reader so the test process can end
        with open(fifo, "w"):
            pass
        t.join(5)
        pytest.fail("import of a FIFO blocked")
    assert result == [cli.EXIT_INPUT]
    assert "not a regular file" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["is", "holds"])
def test_an_output_that_is_or_holds_the_input_is_refused(tmp_path, capsys, where) -> None:
    src = tmp_path / "rec" / "12345-1"
    shutil.copytree(DATA / "12345-1", src)
    out = src if where == "is" else src.parent
    before = sorted(p.name for p in src.iterdir())
    assert cli.main(["import", str(src), "--out", str(out), "--force"]) == cli.EXIT_OUTPUT
    err = capsys.readouterr().err
    assert f"{where} the input" in err, err
    assert sorted(p.name for p in src.iterdir()) == before
    assert (src / "2.txt").read_bytes() == (DATA / "12345-1" / "2.txt").read_bytes()
