"""`orthosis` commands that talk to a device or an armband: provision, record, deploy.

    orthosis provision --port /dev/ttyACM0 --key-file clinic.key
    orthosis record --port /dev/ttyACM0 --key-file clinic.key --out s01.session.csv
    orthosis record --myo C0:FF:EE:00:00:01 --out s01-cues.session.csv   # no device
    orthosis deploy s01.session.csv --port /dev/ttyACM0 --key-file clinic.key --out s01
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from host import protocol
from host.devlink import DeviceLink, LinkError, SerialTransport, load_key


def _link(args: argparse.Namespace, key: bytes | None) -> DeviceLink:
    if getattr(args, "ble", None):
        from host.devlink import BleTransport
        return DeviceLink(BleTransport(args.ble), key=key)
    if not args.port:
        raise LinkError("give the device's --port (USB) or --ble address")
    return DeviceLink(SerialTransport(args.port), key=key, timeout=args.timeout)


def key_file(path: Path, create: bool) -> bytes:
    """The clinic workstation's device secret; made once (32 random bytes, owner-only)."""
    if path.exists():
        return load_key(path)
    if not create:
        raise LinkError(f"{path}: no such key file (run `orthosis provision` first)")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(os.urandom(32))
    return load_key(path)


def cmd_provision(args: argparse.Namespace) -> int:
    key = key_file(args.key_file, create=True)
    with _link(args, key) as dev:
        info = dev.wait_ready()
        dev.provision(key)
        print(f"device {info.device_id.hex()} provisioned with {args.key_file}")
    return 0


def _meta(args: argparse.Namespace) -> dict[str, Any]:
    return {"subject": args.subject, "arm": args.arm,
            "armband_orientation": args.armband_orientation,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "firmware_version": None, "model_version": None}


def cmd_record(args: argparse.Namespace) -> int:
    phases = (protocol.cues_only(args.cycles, args.scale) if args.cues_only or args.myo
              else protocol.table1(args.cycles, args.scale))
    if args.out.exists() and not args.force:
        raise FileExistsError(f"{args.out} exists (use --force to replace it)")
    args.out.unlink(missing_ok=True)
    if args.myo:
        return _record_myo(args, phases)
    key = key_file(args.key_file, create=False)
    with _link(args, key) as dev:
        info = dev.wait_ready()
        meta = {**_meta(args), "firmware_version": f"link v{info.version}",
                "model_version": info.model or None}
        rec = protocol.GuidedRecorder(dev, phases, args.out, meta, operate=not args.cues_only,
                                      screen=None if args.quiet else protocol.text_screen())
        total = rec.duration_s
        print(f"{'cues only' if args.cues_only else 'Table I protocol'}: {len(phases)} "
              f"phases, {total:.1f} s", file=sys.stderr)
        rec.run(timeout_s=total * 3 + 30)
    print(f"\nwrote {args.out} ({rec.rows} rows)")
    return 0


def _record_myo(args: argparse.Namespace, phases: tuple[protocol.Phase, ...]) -> int:
    """The paper's experiment without the device: cues on screen, EMG straight from the
    armband over BLE, each sample labelled with the cue shown when it arrived."""
    from host.myo_recorder import record_myo
    from host.session import SessionWriter

    total = sum(p.seconds for p in phases)
    starts = protocol.phase_starts(phases)
    t0 = time.monotonic()  # the screen's clock, and the one record_myo stamps rows with
    out: list = []
    worker = threading.Thread(target=lambda: out.append(
        record_myo(args.myo, seconds=total)), daemon=True)
    worker.start()
    screen = None if args.quiet else protocol.text_screen()
    while worker.is_alive():
        el = time.monotonic() - t0
        k = protocol.phase_at(starts, el)
        if screen is not None and el < total:
            screen(phases[k].instruction, phases[k].note, starts[k] + phases[k].seconds - el,
                   el / total)
        time.sleep(0.05)
    rec = out[0]
    meta = {**_meta(args), "emg_mode": rec.emg_mode, "rate_hz": rec.rate_hz,
            "firmware_version": ".".join(map(str, rec.firmware)), "protocol": "cues"}
    with SessionWriter(args.out, meta) as w:
        for i, row in enumerate(rec.emg.tolist()):  # labelled with the cue shown on arrival
            k = protocol.phase_at(starts, rec.arrival_s[i] - t0)
            w.append(i / rec.rate_hz, row, phases[k].instruction)
    print(f"\nwrote {args.out} ({len(rec.emg)} samples, {rec.bad_payloads} bad payloads)")
    return 0


def cmd_deploy(args: argparse.Namespace) -> int:
    """Train on the session(s), build the package, install it atomically, start EMG."""
    from host import cli
    from host.flash import build_image, install_device, install_package_emulated

    train_args = cli.parser().parse_args(
        ["train", *map(str, args.sessions), "--out", str(args.out), "--profile", args.profile]
        + (["--force"] if args.force else []))
    rc = cli.cmd_train(train_args)
    if rc:
        return rc
    package = args.out / "package"
    if args.flash:
        install_package_emulated(args.flash, package)
        print(f"installed {package} into the emulated flash {args.flash}")
        return 0
    key = key_file(args.key_file, create=False)
    image = build_image("esp32s3", args.out / "image")
    install_device(image, args.port, package)
    with _link(args, key) as dev:
        dev.wait_ready(timeout=30)
        dev.set_mode("emg")
    print(f"installed {package} on {args.port}; EMG control running")
    return 0


def add_commands(sub: Any, fmt: type, epilog: str) -> None:
    def device_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--port", help="the device's USB serial port (e.g. /dev/ttyACM0)")
        p.add_argument("--ble", metavar="ADDRESS", help="or its BLE address (bonded)")
        p.add_argument("--key-file", type=Path, default=Path("orthosis.key"),
                       help="the clinic's device secret (default ./orthosis.key)")
        p.add_argument("--timeout", type=float, default=5.0, help="link reply timeout, s")

    p = sub.add_parser("provision", formatter_class=fmt, epilog=epilog,
                       help="give a device its secret over USB (once, with physical access)",
                       description="Create the key file if it does not exist and provision "
                                   "the device with it; later commands that move the tendon "
                                   "or change the device are authenticated with it.")
    device_args(p)
    p.set_defaults(func=cmd_provision)

    p = sub.add_parser("record", formatter_class=fmt, epilog=epilog,
                       help="run the guided training protocol and write a labelled session",
                       description="With the device attached: cue, countdown and progress "
                                   "on screen, the tendon commanded at the Table I phases "
                                   "(~45 s for two cycles). --cues-only: open/relax/close "
                                   "cues without moving the tendon. --myo ADDRESS: record an "
                                   "armband directly over BLE, no device.")
    device_args(p)
    p.add_argument("--myo", metavar="ADDRESS", help="record this Myo directly (no device)")
    p.add_argument("--out", type=Path, required=True, help="the .session.csv to write")
    p.add_argument("--cues-only", action="store_true", help="do not move the tendon")
    p.add_argument("--cycles", type=int, default=2, help="protocol cycles (default 2)")
    p.add_argument("--scale", type=float, default=1.0, help="stretch every phase by this")
    p.add_argument("--subject", default="S01")
    p.add_argument("--arm", default="right")
    p.add_argument("--armband-orientation", default="LED towards the back of the hand")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_record)  # `orthosis -q record ...`: no cue display

    p = sub.add_parser("deploy", formatter_class=fmt, epilog=epilog,
                       help="train, build, install the model and start EMG control",
                       description="`orthosis train` on the sessions, then the package "
                                   "installed atomically (mpremote on --port, or into an "
                                   "emulated --flash folder) and EMG control started.")
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    device_args(p)
    p.add_argument("--out", type=Path, required=True, help="training output folder")
    p.add_argument("--profile", default="esp32s3")
    p.add_argument("--flash", type=Path, help="an emulated board's flash folder instead")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_deploy)
