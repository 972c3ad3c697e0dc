"""Maintenance on the emulated board: power on with the button held (physical presence,
the only way a first device secret is accepted), then a host on the USB port."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from hil.serial_port import SerialPort
from host.devlink import DeviceLink, SerialTransport


def session(flash: Path, host: Callable[[str, Rig], None], *, seconds: float = 30.0,
            profile: str = "esp32s3") -> RunResult:
    """Boot `flash` in maintenance mode and run host(port, rig) against it (a host program
    on the USB port's path); the board is switched off when the host is done (or after
    `seconds` of device time)."""
    plant = Plant(PlantParams(), seed=99)
    plant.button = True  # held at power-on ...
    port = SerialPort(pty=True)
    rig = Rig(flash, plant, serial=port, profile=profile, max_speed=5.0)
    rig.at(0.3, lambda r: setattr(r.plant, "button", False))  # ... and let go
    out: list[RunResult] = []

    def run() -> None:
        out.append(rig.run(seconds))

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    try:
        assert port.path is not None
        host(port.path, rig)
    finally:
        rig.stop()
        runner.join(timeout=120)
    return out[0]


def provision(flash: Path, key: bytes, **kw) -> RunResult:
    """What the clinic does once per device: maintenance boot, `orthosis provision`."""
    def host(port: str, rig: Rig) -> None:
        with DeviceLink(SerialTransport(port), timeout=10.0) as dev:
            dev.provision(key)
    return session(flash, host, **kw)
