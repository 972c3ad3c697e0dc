"""`make run`: boot an emulated board's flash (what `make flash` installed) in the rig,
replaying the test half of a recorded session into it, and say whether it runs EMG
control.

    python -m hil.run [--flash build/flash] [--session 12345-1] [--seconds 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import data
from host.firmware import use_firmware

use_firmware()
from core import profiles  # noqa: E402


def run(args: argparse.Namespace) -> int:
    flash = Path(args.flash)
    if not (flash / "main.py").exists():
        raise SystemExit(f"{flash} holds no firmware: `make flash` first")
    rec = data.split_session(data.session_folder(args.session)).test
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode)
    rig = Rig(flash, Plant(PlantParams(), seed=0), replay, profile=args.profile)
    res = rig.run(args.seconds)
    for line in res.console:
        print(line)
    tel = res.telemetry
    opens = int((tel["command"] == 1).sum()) if len(tel) else 0
    print(f"run: {res.sim_s:.1f} s of device time in {res.wall_s:.1f} s, {len(tel)} frames, "
          f"{opens} OPEN; heap peak {res.heap_peak} B of {args.profile}'s "
          f"{profiles.PROFILES[args.profile]['heap']} B")
    refused = res.lines("model refused") + res.lines("EMG link not started")
    if refused:  # the device runs, but not the EMG control it was flashed for
        print(f"run: {args.profile} does not run EMG control: {refused[0]}")
        return 1
    if res.returncode not in (0, None):
        return 1
    print(f"run: {args.profile} runs EMG control (model loaded, Myo link up)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.run", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="esp32s3")
    ap.add_argument("--session", default="12345-1", help="myo-readings session to replay")
    ap.add_argument("--flash", default="build/flash", help="emulated flash folder")
    ap.add_argument("--seconds", type=float, default=20.0)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
