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


# the verdict on what the device did (REVIEW s17 F3: each of these passed before) ---------

_H = "heap_live=40512 worst_us=900 worst_gc_us=900 slow=0 overruns=0 steps=%d frames=%d"
_BOOT = ["1:200.000 I BOOT mode=0 emg_mode=3 stroke=20.0",
         "1:300.000 E FAULT LOADCELL_SILENT", "1:300.000 E FAULT EMG_TIMEOUT",
         "1:500.000 I TARE offset=160916", "1:800.000 I MYO streaming EMG mode 3, battery 85%"]


def _soak_log(head: list[str], frames_per_step: float = 0.5, n: int = 24) -> list[str]:
    """4 h of HEALTH records every 10 min and a clean STOP after `head`."""
    lines = list(head)
    for k in range(1, n + 1):
        steps = 60000 * k
        lines.append(f"1:{600000.0 * k:.3f} I HEALTH " + _H % (steps, steps * frames_per_step))
    steps = 60000 * n
    lines.append(f"1:{600000.0 * n + 1:.3f} I STOP steps={steps} "
                 f"frames={int(steps * frames_per_step)} heap_peak=50000 heap_hw=60000 "
                 "bad=0 overruns=0 slow=0 worst_us=900 worst_gc_us=900 log_lost=0 gcs=14400 "
                 "long_gcs=0")
    return lines


def _judge(tmp: Path, logged: list[str], extra: tuple[str, ...] = (),
           sim_s: float = 4 * 3600.0) -> list[str]:
    (tmp / "events.log").write_text("".join(ln + "\n" for ln in logged))
    empty = np.zeros(0)
    res = RunResult(console=logged + list(extra), telemetry=empty, trace=empty,
                    conversions=empty, sim_s=sim_s, wall_s=1.0, returncode=0, flash=tmp)
    return soak.judge(res, hours=4.0)[0]


def test_a_clean_soak_passes_its_boot_faults_included(tmp_path: Path) -> None:
    assert _judge(tmp_path, _soak_log(_BOOT), ("EMU host stalls left out: 130, 350 ms",)) == []


def test_a_latched_fault_at_boot_fails(tmp_path: Path) -> None:
    head = _BOOT[:1] + ["1:12.500 E FAULT CONFIG"] + _BOOT[1:]
    assert any("faults" in f for f in _judge(tmp_path, _soak_log(head)))


def test_a_model_dropped_or_a_mode_change_fails(tmp_path: Path) -> None:
    head = _BOOT + ["1:60000.000 W PACKAGE model failed at run time: IndexError(); button only"]
    assert any("errors" in f for f in _judge(tmp_path, _soak_log(head)))
    head = [_BOOT[0].replace("mode=0", "mode=1")] + _BOOT[1:]
    assert any("EMG mode" in f for f in _judge(tmp_path, _soak_log(head)))


def test_no_emg_frames_or_a_short_run_fails(tmp_path: Path) -> None:
    assert any("frames" in f for f in _judge(tmp_path, _soak_log(_BOOT, 0.0)))
    assert any("device time" in f for f in _judge(tmp_path, _soak_log(_BOOT), sim_s=3600.0))
    assert any("tared" in f for f in _judge(tmp_path, _soak_log(_BOOT[:1])))


def test_stalls_left_out_beyond_one_in_10_steps_fail(tmp_path: Path) -> None:
    """24 x 60000 steps: a firmware path past the guard in every 8th step fails, the
    host's holds (one in 30 steps here) do not."""
    fails = _judge(tmp_path, _soak_log(_BOOT), ("EMU host stalls left out: 180000, 4800 ms",))
    assert any("stalls" in f for f in fails)
    fails = _judge(tmp_path, _soak_log(_BOOT), ("EMU host stalls left out: 48000, 2700 ms",))
    assert not any("stalls" in f for f in fails), fails


def test_collections_longer_than_three_periods_fail_beyond_one_in_a_thousand(
        tmp_path: Path) -> None:
    """One collecting period in thousands is the host's hold landing on it (hil/cost.py);
    a firmware whose collections run long does so in every one; and none may pass 200 ms,
    nor may a firmware that does not count them (REVIEW helper-25 F1)."""
    def log(long_gcs: int, worst_gc_us: int = 50000, counted: bool = True) -> list[str]:
        lines = _soak_log(_BOOT)
        lines[-1] = lines[-1].replace("worst_gc_us=900", f"worst_gc_us={worst_gc_us}")
        lines[-1] = lines[-1].replace("long_gcs=0", f"long_gcs={long_gcs}") if counted \
            else lines[-1].replace(" gcs=14400 long_gcs=0", "")
        return lines

    assert _judge(tmp_path, log(2)) == []
    assert any("collecting periods" in f for f in _judge(tmp_path, log(20)))
    assert any("a collection took" in f for f in _judge(tmp_path, log(1, 382000)))
    assert any("did not count" in f for f in _judge(tmp_path, log(0, counted=False)))


def test_a_rare_long_step_fails_however_rare(tmp_path: Path) -> None:
    lines = _soak_log(_BOOT)
    lines[-1] = lines[-1].replace("worst_us=900", "worst_us=253000")
    assert any("a period's work took" in f for f in _judge(tmp_path, lines))


def test_host_cpu_left_out_beyond_4_us_a_step_fails(tmp_path: Path) -> None:
    """REVIEW helper-25 F2: a 37 us native call every 20th step made 0.097 stalls a step,
    under the count's limit, and 4.7 us left out a step against the host's 2 to 2.3."""
    fails = _judge(tmp_path, _soak_log(_BOOT), ("EMU host stalls left out: 70000, 6800 ms",))
    assert any("left out" in f for f in fails)
    fails = _judge(tmp_path, _soak_log(_BOOT), ("EMU host stalls left out: 50000, 3300 ms",))
    assert not any("left out" in f for f in fails), fails


def test_a_heap_that_grows_and_shrinks_back_fails(tmp_path: Path) -> None:
    """REVIEW helper-26: only the last HEALTH record was compared with the first."""
    lines = _soak_log(_BOOT)
    mid = len(_BOOT) + 12
    lines[mid] = lines[mid].replace("heap_live=40512", "heap_live=70512")
    assert any("grew 30000" in f for f in _judge(tmp_path, lines))
