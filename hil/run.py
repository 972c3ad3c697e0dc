"""`make run`: boot an emulated board's flash (what `make flash` installed) in the rig,
replaying the test half of a recorded session into it, and say whether it runs EMG
control.

    python -m hil.run [--flash build/flash] [--session 12345-1] [--seconds 20]

It is judged on what the device did, not on the absence of error lines: the model
loaded (a package built for this profile), the Myo link streaming, EMG frames arriving
until the end of the run, the device in EMG mode and armed in it, no fault left active,
and one boot (no watchdog reset). Anything missing is named and the exit code is 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from codegen import unixport
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from host import data, eventlog
from host.firmware import use_firmware

use_firmware()
from core import modelpkg, profiles  # noqa: E402

MODE_EMG = 0  # core.app.MODE_EMG
FRAME_GAP_S = 1.0  # frames must reach the end of the run: no gap longer than the
# firmware's EMG timeout (config emg_timeout_ms) before it


def judge(res: RunResult, profile: str, package_profile: str | None) -> list[str]:
    """What keeps the run from being EMG control, each as a short phrase; [] if nothing."""
    missing: list[str] = []
    recs = eventlog.records(res.boot_console(len(res.boots) - 1) if res.boots else res.console)
    texts = [f"{r.code} {r.text}" for r in recs]

    def seen(prefix: str) -> bool:
        return any(t.startswith(prefix) for t in texts)

    if len(res.boots) > 1:
        missing.append(f"the board reset {len(res.boots) - 1} time(s) "
                       f"({', '.join(b.cause for b in res.boots[1:])})")
    if not seen("MODEL loaded"):
        why = next((t for t in texts if "model refused" in t), "no MODEL loaded line")
        missing.append(f"no model ({why})")
    if package_profile is not None and package_profile != profile:
        missing.append(f"the flash's model package is built for {package_profile}, not "
                       f"{profile} (`make flash PROFILE={profile}`)")
    boot = next((r.text for r in recs if r.code == "BOOT" and r.text.startswith("mode=")), None)
    if boot is None or not boot.startswith(f"mode={MODE_EMG} "):
        missing.append(f"not booted in EMG mode ({boot or 'no BOOT line'}; config.json "
                       "\"mode\": \"emg\")")
    for link_ in ("EMG link not started", "host link over BLE not started"):
        started = next((t for t in texts if link_ in t), None)
        if started:
            missing.append(started)
    if not seen("MYO streaming"):
        missing.append("the Myo link never came up (no MYO streaming line: armband "
                       "address, range, or the armband asleep)")
    if not seen(f"ARMED resuming mode {MODE_EMG}"):
        missing.append("EMG control never armed")
    tel = res.telemetry
    emg = tel[tel["mode"] == MODE_EMG] if len(tel) else tel
    if not len(emg):
        missing.append("0 EMG frames in EMG mode")
    else:
        last_s = (res.sim_s * 1e6 - float(emg["t_us"][-1])) / 1e6
        if last_s > FRAME_GAP_S:
            missing.append(f"EMG frames stopped {last_s:.1f} s before the end")
        if int(tel["mode"][-1]) != MODE_EMG:
            missing.append(f"left EMG mode (mode {int(tel['mode'][-1])} at the end)")
    active: list[str] = []
    for r in recs:
        if r.code == "FAULT" and r.word not in active:
            active.append(r.word)
        elif r.code == "CLEAR" and r.word in active:
            active.remove(r.word)
    if active:
        missing.append(f"fault(s) active at the end: {', '.join(active)}")
    if res.returncode not in (0, None):
        missing.append(f"the firmware exited with {res.returncode}")
    return missing


def _package_profile(flash: Path) -> str | None:
    try:
        manifest = json.loads((flash / modelpkg.PACKAGE_DIR / "manifest.json").read_text())
    except (OSError, ValueError):
        return None  # no package: the device says so (no MODEL loaded line)
    return manifest.get("profile")


def run(args: argparse.Namespace) -> int:
    flash = Path(args.flash)
    if not (flash / "main.py").exists():
        raise SystemExit(f"{flash} holds no firmware: `make flash` first")
    rec = data.split_session(data.session_folder(args.session)).test
    replay = Replay(rec.emg, rec.rate_hz, rec.emg_mode, loop=True)  # an armband streams on
    rig = Rig(flash, Plant(PlantParams(), seed=0), replay, profile=args.profile)
    res = rig.run(args.seconds)
    for line in res.console:
        print(line)
    tel = res.telemetry
    in_emg = tel["mode"] == MODE_EMG if len(tel) else np.zeros(0, bool)
    opens = int(((tel["command"] == 1) & in_emg).sum()) if len(tel) else 0
    interp = unixport.select()
    print(f"run: {res.sim_s:.1f} s of device time in {res.wall_s:.1f} s, {len(tel)} frames "
          f"({int(in_emg.sum())} in EMG mode, {opens} OPEN commands there); heap peak "
          f"{res.heap_peak} B of {args.profile}'s {profiles.PROFILES[args.profile]['heap']} B "
          f"in {interp.label}")
    missing = judge(res, args.profile, _package_profile(flash))
    if missing:
        print(f"run: {args.profile} does not run EMG control: {'; '.join(missing)}")
        return 1
    print(f"run: {args.profile} runs EMG control (model loaded, Myo streaming, EMG frames "
          "to the end, EMG mode armed, no fault)")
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
