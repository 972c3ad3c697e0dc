"""Host-link and radio figures (make bench): telemetry throughput and host -> device ->
host round trip over the emulated board's pty with the host's real pyserial code, and
BLE notification -> decoded frame latency in device time. On every interpreter there is
(codegen.unixport.interpreters): the 32-bit frozen build (device-representative) and,
labelled, the 64-bit wrapper while it exists.

    python -m hil.bench_link --build build/bench
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from codegen import unixport
from codegen.measure import unix_march
from hil import demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from hil.serial_port import SerialPort
from host.devlink import DeviceLink, SerialTransport
from host.flash import build_image, install_emulated


def measure(build: Path, seconds: float = 60.0, pings: int = 200,
            interp: unixport.Interpreter | None = None) -> dict:
    interp = interp or unixport.select()
    tag = "" if interp == unixport.select() else f"-{interp.bits}"
    image = build_image("emu", build / f"image-link{tag}", march=unix_march(interp),
                        frozen=interp.frozen)
    flash = install_emulated(image, build / f"flash-link{tag}", None,
                             dict(demo.device_config(PlantParams(), 20.0), mode="button"))
    (flash / "secret.bin").unlink(missing_ok=True)
    rec = demo.split_session(demo.DATA / "12345-1").test
    port = SerialPort(pty=True)
    rig = Rig(flash, Plant(PlantParams(), seed=0), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              serial=port, micropython=interp.path, frozen=interp.frozen)
    out: list = []
    runner = threading.Thread(target=lambda: out.append(rig.run(seconds)), daemon=True)
    dev = DeviceLink(SerialTransport(port.path), timeout=10.0)
    wall0 = time.perf_counter()
    runner.start()
    dev.hello()
    rtts = []
    for _ in range(pings):
        t0 = time.perf_counter()
        dev.hello()
        rtts.append(time.perf_counter() - t0)
    runner.join()
    wall = time.perf_counter() - wall0
    time.sleep(0.2)
    dev.close()
    res = out[0]
    tel = res.telemetry
    lat = (tel["sent_us"] - tel["t_us"]) / 1000.0
    sim = res.sim_s
    return {
        "telemetry_frames": len(dev.telemetry),
        "telemetry_per_device_s": len(dev.telemetry) / sim,
        "telemetry_frames_per_wall_s": len(dev.telemetry) / wall,
        "serial_bytes_per_wall_s": port.written / wall,
        "rtt_wall_ms_median": 1000 * statistics.median(rtts),
        "rtt_wall_ms_p95": 1000 * float(np.percentile(rtts, 95)),
        "notify_to_frame_device_ms_mean": float(lat.mean()),
        "notify_to_frame_device_ms_max": float(lat.max()),
        "speed_x": res.speed,
        "interpreter": interp.label,
        "bits": interp.bits,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=Path("build/bench"))
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args(argv)
    runs = [measure(args.build, args.seconds, interp=i) for i in unixport.interpreters()]
    print("host link over the emulated pty (host: pyserial; device: MicroPython unix port)")
    for r in runs:
        print(f" {'32-bit (device)' if r['bits'] == 32 else str(r['bits']) + '-bit (labelled)'}:"
              f" {r['interpreter']}")
        print(f"  telemetry            {r['telemetry_per_device_s']:.1f} frames per device "
              f"second, {r['telemetry_frames_per_wall_s']:.0f} frames/s and "
              f"{r['serial_bytes_per_wall_s'] / 1000:.1f} kB/s of wall time")
        print(f"  host->device->host   {r['rtt_wall_ms_median']:.2f} ms median, "
              f"{r['rtt_wall_ms_p95']:.2f} ms p95 (wall; HELLO -> INFO)")
        print(f"  BLE notify -> frame  {r['notify_to_frame_device_ms_mean']:.2f} ms mean, "
              f"{r['notify_to_frame_device_ms_max']:.2f} ms max (device time: radio IRQ to "
              "the control task's telemetry)")
    args.build.mkdir(parents=True, exist_ok=True)
    (args.build / "bench_link.json").write_text(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
