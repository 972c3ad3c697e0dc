"""hil.soak's verdict on a run's event log: the flash keeps the newest records (two files,
rotated), each as logged; a record missing or changed there is a failure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil import soak
from hil.rig import RunResult

HEALTH = "heap_live=40512 worst_us=900 worst_gc_us=900 slow=0 steps=100"


def _run(tmp: Path, console: list[str], old: list[str], new: list[str]) -> RunResult:
    (tmp / "events.old.log").write_text("".join(ln + "\n" for ln in old))
    (tmp / "events.log").write_text("".join(ln + "\n" for ln in new))
    empty = np.zeros(0)
    return RunResult(console=console, telemetry=empty, trace=empty, conversions=empty,
                     sim_s=1.0, wall_s=1.0, returncode=0, flash=tmp)


def _log(n: int) -> list[str]:
    lines = [f"1:{600.0 * (k + 1):.3f} I HEALTH {HEALTH}" for k in range(n)]
    return lines + [f"1:{600.0 * (n + 1):.3f} I STOP steps=100 slow=0 log_lost=0 "
                    "worst_gc_us=900"]


def _verdict(tmp: Path, old: list[str], new: list[str], logged: list[str]) -> list[str]:
    fails, _ = soak.judge(_run(tmp, ["not a record"] + logged, old, new))
    return [f for f in fails if "flash log" in f]


def test_the_newest_records_on_flash_as_logged_pass(tmp_path: Path) -> None:
    logged = _log(6)
    assert _verdict(tmp_path, logged[2:4], logged[4:], logged) == []  # two rotated out
    assert _verdict(tmp_path, logged[:3], logged[3:], logged) == []  # none


def test_a_missing_or_changed_record_fails(tmp_path: Path) -> None:
    logged = _log(6)
    assert _verdict(tmp_path, logged[2:4], logged[5:], logged)  # one lost mid-log
    changed = logged[4:-1] + [logged[-1].replace("STOP", "STOQ")]
    assert _verdict(tmp_path, logged[2:4], changed, logged)
    assert _verdict(tmp_path, [], [], logged)  # nothing on flash at all
