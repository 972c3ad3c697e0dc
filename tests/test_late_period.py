"""A period the loop is late for is not a sensor fault (issue 9).

The ESP32-S3's flash stalls the CPU while it erases a sector: 45 ms typically, up to
400 ms at a NOR chip's datasheet maximum (W25Q/GD25Q). The soak found the load cell
declared silent after every long period: the conversion read in the period after the
stall was aged by the stall's length, so a live HX711 looked dead and the hand was
released in normal use. Here the event log is made to start a new sector while the hand
is open (a phone connecting over BLE writes the line), with the cost model on (that is
what charges the erase). The line waits for the flash until the motor is no longer driven
(core.app: the PWM would keep its duty, unwatched, through the erase)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil import faults as matrix
from hil.faults import Fault
from hil.rig import Rig
from host import eventlog

ERASE_MS = 400.0
SECTOR = 4096


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> matrix.Bench:
    return matrix.Bench(tmp_path_factory.mktemp("late"), cost=62.0)


def _next_append_erases(rig: Rig) -> None:
    """Fill events.log to one byte short of a sector boundary: the firmware's next line
    starts a new sector, and the board charges its erase."""
    log = Path(rig.flash) / "events.log"
    size = log.stat().st_size
    pad = -(size + 1) % SECTOR
    if pad:
        with log.open("a") as f:
            f.write("#" * (pad - 1) + "\n")


def test_a_flash_erase_at_the_datasheet_maximum_is_a_late_period_not_a_fault(bench):
    f = Fault("EMG use, a sector erase at 400 ms", "-", lambda r: None, "", mode="emg",
              run_s=24.0)
    rig = bench.rig(f, 1)
    rig.flash_erase_ms = ERASE_MS
    at = matrix.at_open(bench)
    rig.at(at, _next_append_erases)
    rig.at(at + 0.2, lambda r: r.host_radio.connect())  # the app logs it: that line erases
    res = rig.run(at + 14.0)
    records = eventlog.records(res.console)
    stop = [r.text for r in records if r.code == "STOP"]
    assert stop and _field(stop[-1], "worst_us") >= ERASE_MS * 1000, \
        "no period was late by the erase: the test did not test"
    # the erase: the one stretch without a sync that long; the motor was off through it
    t, duty = res.trace["t_us"], res.trace["duty"]
    gaps = [i for i in range(1, len(t)) if t[i] - t[i - 1] >= ERASE_MS * 1000]
    assert gaps, "no stretch of the erase's length in the trace"
    assert all(duty[i] == 0 for i in gaps), [(t[i], duty[i]) for i in gaps]
    assert (duty[t > (at + 0.2) * 1e6] != 0).any(), "the motor was never driven after it"
    faults = [r.text for r in records if r.code == "FAULT"
              and r.t_ms >= at * 1000]
    assert not faults, faults
    assert not res.resets


def _field(text: str, name: str) -> int:
    for word in text.split():
        key, _, value = word.partition("=")
        if key == name:
            return int(value)
    raise KeyError(name)
