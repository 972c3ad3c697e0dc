"""`orthosis` commands that talk to a device or an armband: provision, status, log, record,
deploy (and `clinic`, the page that does all of it: host/clinic/).

    orthosis provision --port /dev/ttyACM0 --key-file clinic.key
    orthosis status --port /dev/ttyACM0 --key-file clinic.key
    orthosis log --port /dev/ttyACM0
    orthosis record --port /dev/ttyACM0 --key-file clinic.key --out s01.session.csv
    orthosis record --myo C0:FF:EE:00:00:01 --out s01-cues.session.csv   # no device
    orthosis deploy s01.session.csv --port /dev/ttyACM0 --key-file clinic.key --out s01

Every device error is one line that says what to do (host.devlink.Unreachable: exit 6;
the device refused: exit 4), and nothing is written: the device is reached before any
file is made, and a recording becomes its file only when the protocol completes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from host import eventlog, protocol
from host.devlink import (
    MODE_NAMES,
    DeviceLink,
    LinkError,
    Refused,
    SerialTransport,
    Unreachable,
    load_key,
)
from host.firmware import use_firmware

use_firmware()
from core import faults, link  # noqa: E402


def open_link(port: str | None, ble: str | None, key: bytes | None,
              timeout: float = 5.0) -> DeviceLink:
    """The device over USB (`port`) or BLE (`ble`, a bonded address)."""
    if ble:
        from host.devlink import BleTransport
        return DeviceLink(BleTransport(ble), key=key, timeout=timeout)
    if not port:
        raise Unreachable("give the device's --port (USB, e.g. /dev/ttyACM0) or --ble ADDRESS")
    return DeviceLink(SerialTransport(port), key=key, timeout=timeout)


def _link(args: argparse.Namespace, key: bytes | None) -> DeviceLink:
    return open_link(args.port, getattr(args, "ble", None), key, args.timeout)


def key_file(path: Path, create: bool) -> bytes:
    """The clinic workstation's device secret (`create`: a new one if there is none yet,
    written only by `save_key` once the device took it)."""
    if path.exists():
        return load_key(path)
    if not create:
        raise LinkError(f"{path}: no such key file (run `orthosis provision` first, or give "
                        "--key-file)")
    return os.urandom(32)


def save_key(path: Path, key: bytes) -> None:
    """Owner-only, created exclusively: an existing secret is never overwritten."""
    if path.exists():
        return
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)


def provision(dev: DeviceLink, key_path: Path) -> bytes:
    """Give the device the clinic's secret (made if there is none) and keep the key file
    only once the device has it."""
    key = key_file(key_path, create=True)
    if not key_path.parent.is_dir():
        raise FileNotFoundError(f"{key_path.parent}: no such folder for the key file")
    try:
        dev.provision(key)
    except Refused as e:
        if e.reason == link.R_DENIED:
            raise LinkError("the device takes a first secret only in maintenance mode: "
                            "switch it off, hold its button while switching it on, and "
                            "provision again") from e
        raise
    save_key(key_path, key)
    return key


def cmd_provision(args: argparse.Namespace) -> int:
    # a device that has a secret takes a new one signed with it: the key file's, if any
    current = load_key(args.key_file) if args.key_file.is_file() else None
    with _link(args, current) as dev:
        if getattr(args, "ble", None):
            raise LinkError("provisioning needs USB (--port): the device refuses it over BLE")
        info = dev.wait_ready()
        provision(dev, args.key_file)
        print(f"device {info.device_id.hex()} provisioned with {args.key_file}")
    return 0


# ---------------------------------------------------------------------------- status, log


@dataclass
class Status:
    device_id: str
    link_version: int
    provisioned: bool
    mode: str
    faults: list[str]
    model: dict[str, Any]
    armband: str  # what the device's log last said about the Myo
    armband_battery: int | None  # percent, from that line; None: not reported yet
    emg_streaming: bool  # telemetry arrives (one record per EMG frame)

    def lines(self) -> list[str]:
        model = self.model.get("model_id") or "none (button control only)"
        lo, lc = self.model.get("l_open"), self.model.get("l_close")
        th = f", L_O {lo / 1000:.2f}, L_C {lc / 1000:.2f}" if lo is not None and lc else ""
        batt = "not reported yet" if self.armband_battery is None else f"{self.armband_battery} %"
        return [f"device    {self.device_id} (link v{self.link_version}, "
                f"{'provisioned' if self.provisioned else 'NOT provisioned'})",
                f"mode      {self.mode}",
                f"faults    {', '.join(self.faults) or 'none'}",
                f"model     {model}{th}",
                f"armband   {self.armband or 'no news yet'}; EMG "
                f"{'streaming' if self.emg_streaming else 'not streaming'}; battery {batt}"]


def device_status(dev: DeviceLink, log_text: str | None = None) -> Status:
    info = dev.hello()
    try:
        model = dev.model_info()
    except LinkError:
        model = {}
    log_text = dev.fetch_log() if log_text is None else log_text
    myo_lines = [r for r in eventlog.records(log_text.splitlines() + dev.logs)
                 if r.code == "MYO"]
    armband, battery = "", None
    for r in myo_lines:
        armband = r.text
        if "battery" in r.text:
            digits = r.text.rsplit("battery", 1)[1].strip(" %")
            battery = int(digits) if digits.isdigit() else battery
    n = len(dev.telemetry)
    time.sleep(0.1)
    return Status(info.device_id.hex(), info.version, info.provisioned,
                  MODE_NAMES.get(info.mode, "?"), faults.names(info.faults) or [], model,
                  armband, battery, len(dev.telemetry) > n)


def cmd_status(args: argparse.Namespace) -> int:
    with _link(args, None) as dev:
        st = device_status(dev)
        if args.json:
            print(json.dumps(st.__dict__, indent=1))
        else:
            print("\n".join(st.lines()))
    return 0


def cmd_log(args: argparse.Namespace) -> int:
    with _link(args, None) as dev:
        dev.hello()
        text = dev.fetch_log()
    recs = eventlog.records(text.splitlines())
    if args.level:
        recs = [r for r in recs if r.level in args.level.upper()]
    if args.tail:
        recs = recs[-args.tail:]
    for r in recs:
        print(f"boot {r.boot:3d} {r.t_ms / 1000:10.3f} s  {r.level} {r.code:7s} {r.text}")
    if not recs:
        print("the event log is empty" + (" at that level" if args.level else ""))
    return 0


# --------------------------------------------------------------------------------- record


def _meta(args: argparse.Namespace) -> dict[str, Any]:
    return {"subject": args.subject, "arm": args.arm,
            "armband_orientation": args.armband_orientation,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "firmware_version": None, "model_version": None}


def check_output(path: Path, force: bool) -> None:
    """Before anything starts: the session could be written there."""
    if path.exists() and not force:
        raise FileExistsError(f"{path}: already exists (use --force to replace it)")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path.parent}: no such folder for the session file")
    if not os.access(path.parent, os.W_OK):
        raise PermissionError(f"{path.parent}: not writable; choose another --out")


def cmd_record(args: argparse.Namespace) -> int:
    phases = (protocol.cues_only(args.cycles, args.scale) if args.cues_only or args.myo
              else protocol.table1(args.cycles, args.scale))
    check_output(args.out, args.force)
    if args.myo:
        return _record_myo(args, phases)
    key = key_file(args.key_file, create=False)
    with _link(args, key) as dev:
        info = dev.wait_ready()
        meta = {**_meta(args), "firmware_version": f"link v{info.version}",
                "model_version": info.model or None}
        if args.force:
            args.out.unlink(missing_ok=True)
        rec = protocol.GuidedRecorder(dev, phases, args.out, meta, operate=not args.cues_only,
                                      screen=None if args.quiet else protocol.text_screen())
        if not args.quiet:
            print(f"{'cues only' if args.cues_only else 'Table I protocol'}: {len(phases)} "
                  f"phases, {rec.duration_s:.1f} s", file=sys.stderr)
        rec.run(timeout_s=rec.duration_s * 3 + 30)
    print(f"\nwrote {args.out} ({rec.rows} rows)")
    return 0


def _record_myo(args: argparse.Namespace, phases: tuple[protocol.Phase, ...]) -> int:
    """The paper's experiment without the device: cues on screen, EMG straight from the
    armband over BLE, each sample labelled with the cue shown when it arrived. The cues
    start only once the armband streams."""
    from host.myo_recorder import record_myo
    from host.session import SessionWriter

    total = sum(p.seconds for p in phases)
    starts = protocol.phase_starts(phases)
    out: list = []
    failed: list[BaseException] = []
    streaming = threading.Event()

    def work() -> None:
        try:
            out.append(record_myo(args.myo, seconds=total, streaming=streaming))
        except BaseException as e:  # reported by the main thread, in one line
            failed.append(e)

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    while not streaming.wait(0.05):
        if not worker.is_alive():
            e = failed[0] if failed else RuntimeError("no recording")
            raise Unreachable(f"cannot record the Myo {args.myo}: "
                              f"{str(e).strip() or type(e).__name__} (is Bluetooth on and "
                              "the armband charged, awake and in range?)")
    t0 = time.monotonic()  # the screen's clock, and the one record_myo stamps rows with
    screen = None if args.quiet else protocol.text_screen()
    while worker.is_alive():
        el = time.monotonic() - t0
        k = protocol.phase_at(starts, el)
        if screen is not None and el < total:
            screen(phases[k].instruction, phases[k].note, starts[k] + phases[k].seconds - el,
                   el / total)
        time.sleep(0.05)
    if failed or not out:
        e = failed[0] if failed else RuntimeError("no recording")
        raise Unreachable(f"the Myo {args.myo} stopped mid-recording: {e}; nothing written")
    rec = out[0]
    meta = {**_meta(args), "emg_mode": rec.emg_mode, "rate_hz": rec.rate_hz,
            "firmware_version": ".".join(map(str, rec.firmware)), "protocol": "cues"}
    if args.force:
        args.out.unlink(missing_ok=True)
    partial = args.out.with_name(f".{args.out.name}.partial-{os.getpid()}")
    try:
        with SessionWriter(partial, meta) as w:
            for i, row in enumerate(rec.emg.tolist()):  # labelled with the cue shown on arrival
                k = protocol.phase_at(starts, rec.arrival_s[i] - t0)
                w.append(i / rec.rate_hz, row, phases[k].instruction)
        os.replace(partial, args.out)
    finally:
        partial.unlink(missing_ok=True)
    print(f"\nwrote {args.out} ({len(rec.emg)} samples, {rec.bad_payloads} bad payloads)")
    return 0


# --------------------------------------------------------------------------------- deploy


def wait_for_model(dev: DeviceLink, model_id: str, timeout_s: float = 60.0) -> None:
    """After an install the board restarts: HELLO until it is back with the new model."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            info = dev.wait_ready(timeout=2.0)
            if info.model == model_id:
                return
        except Unreachable:
            if dev.error is not None:
                raise
        if time.monotonic() > deadline:
            raise Unreachable(f"the device did not come back with model {model_id} within "
                              f"{timeout_s:g} s (check it restarted; `orthosis log` tells why)")
        time.sleep(0.2)


def start_emg(dev: DeviceLink) -> None:
    """EMG control now, and at every boot from now on."""
    dev.set_mode("emg")
    dev.config_set(mode="emg")


def install(package: Path, *, port: str | None, flash: Path | None, profile: str,
            image_dir: Path, key: bytes | None = None) -> None:
    """The package onto the device, signed with its key, atomically: into an emulated
    board's flash folder (whose board restarts on it, as mpremote's reset does a real
    one; key: that board's own by default), else over USB with mpremote (the port must be
    free: no DeviceLink open on it)."""
    from host.flash import build_image, install_device, install_package_emulated

    if flash is not None:
        install_package_emulated(flash, package, key=key)
        return
    if not port:
        raise LinkError("installing a model needs the USB --port (mpremote), or --flash for "
                        "an emulated board; BLE cannot install")
    image = build_image(profile, image_dir)
    install_device(image, port, package, key=key)


def emulated_flash_config(flash: Path, **changes: object) -> None:
    """config.json of an emulated board that is not running, changed with the firmware's
    own checked, atomic writer."""
    from core import config

    try:
        config.save(str(flash), changes)
    except ValueError as e:
        raise LinkError(f"{flash}/config.json: {e}") from None


def cmd_deploy(args: argparse.Namespace) -> int:
    """Train on the session(s), build the package, install it atomically, start EMG."""
    from host import cli

    if getattr(args, "ble", None):
        raise LinkError("deploy installs over USB (--port) or into --flash; BLE cannot "
                        "install a model")
    if args.out.exists() and not args.force:
        raise FileExistsError(f"{args.out}: already exists (use --force to replace it)")
    for s in args.sessions:
        if not Path(s).exists():
            raise FileNotFoundError(f"{s}: no such session file")
    key = None
    if args.port:  # reach the device before training: a wrong port fails in a second
        key = key_file(args.key_file, create=False)
        with _link(args, key) as dev:
            dev.wait_ready()
    train_args = cli.parser().parse_args(
        ["train", *map(str, args.sessions), "--out", str(args.out), "--profile", args.profile]
        + (["--force"] if args.force else []) + (["-q"] if args.quiet else []))
    rc = cli.cmd_train(train_args)
    if rc:
        return rc
    package = args.out / "package"
    model_id = json.loads((package / "manifest.json").read_text())["model_id"]
    install(package, port=args.port, flash=args.flash, profile=args.profile,
            image_dir=args.out / "image", key=key)
    if not args.port:  # an emulated board that is not running: EMG at its next boot
        assert args.flash is not None
        emulated_flash_config(args.flash, mode="emg")
        print(f"installed {package} into the emulated flash {args.flash}; EMG control at "
              "its next boot")
        return 0
    with _link(args, key) as dev:
        wait_for_model(dev, model_id)
        start_emg(dev)
    print(f"installed {model_id} on {args.port}; EMG control running (and at every boot)")
    return 0


# ----------------------------------------------------------------------------- the parser


def device_args(p: argparse.ArgumentParser, key: bool = True,
                or_else: tuple[str, ...] | None = ()) -> None:
    """--port, --ble and the link's options. One of --port, --ble or the command's own
    `or_else` options (dests) is required (cli.main: a usage error, exit 2, before anything
    is opened); None: none is (the clinic page connects later)."""
    p.add_argument("--port", help="the device's USB serial port (e.g. /dev/ttyACM0)")
    p.add_argument("--ble", metavar="ADDRESS", help="or its BLE address (bonded)")
    if or_else is not None:
        p.set_defaults(device_from=("port", "ble", *or_else), usage_error=p.error)
    if key:
        p.add_argument("--key-file", type=Path, default=Path("orthosis.key"),
                       help="the clinic's device secret (default ./orthosis.key)")
    p.add_argument("--timeout", type=float, default=5.0, help="link reply timeout, s")


def _levels(text: str) -> str:
    """--level: event-log levels (firmware/core/log.py writes I, W and E)."""
    if not text or set(text.upper()) - set("IWE"):
        raise argparse.ArgumentTypeError(f"{text!r}: give levels among I, W, E (e.g. WE)")
    return text.upper()


def add_commands(sub: Any, fmt: type, epilog: str, common: argparse.ArgumentParser) -> None:
    kw: dict[str, Any] = {"formatter_class": fmt, "epilog": epilog, "parents": [common]}
    p = sub.add_parser("provision", **kw,
                       help="give a device its secret over USB (once, with physical access)",
                       description="Provision the device with the key file's secret (a new "
                                   "one, created once the device has taken it, if the file "
                                   "does not exist); later commands that move the tendon or "
                                   "change the device are authenticated with it.")
    device_args(p)
    p.set_defaults(func=cmd_provision)

    p = sub.add_parser("status", **kw, help="the device's mode, faults, model and armband",
                       description="Ask the device (no secret needed) for its mode, active "
                                   "faults, model, and what its log last said about the Myo "
                                   "(connection, battery).")
    device_args(p, key=False)
    p.add_argument("--json", action="store_true", help="as JSON")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("log", **kw, help="the device's event log",
                       description="Fetch the device's event log (events.log on its flash: "
                                   "boot count, uptime, level, code, text) and print it.")
    device_args(p, key=False)
    p.add_argument("--tail", type=int, help="only the last N records")
    p.add_argument("--level", type=_levels,
                   help="only these levels of I, W, E, e.g. WE (warnings and errors)")
    p.set_defaults(func=cmd_log)

    p = sub.add_parser("record", **kw,
                       help="run the guided training protocol and write a labelled session",
                       description="With the device attached: cue, countdown and progress "
                                   "on screen, the tendon commanded at the Table I phases "
                                   "(~45 s for two cycles). --cues-only: open/relax/close "
                                   "cues with the device in monitor mode (never actuating). "
                                   "--myo ADDRESS: record an armband directly over BLE, no "
                                   "device. The device is back in its previous mode after; "
                                   "the file appears only when the protocol completes.")
    device_args(p, or_else=("myo",))
    p.add_argument("--myo", metavar="ADDRESS", help="record this Myo directly (no device)")
    p.add_argument("--out", type=Path, required=True, help="the .session.csv to write")
    p.add_argument("--cues-only", action="store_true", help="do not move the tendon")
    p.add_argument("--cycles", type=int, default=2, help="protocol cycles (default 2)")
    p.add_argument("--scale", type=float, default=1.0, help="stretch every phase by this")
    p.add_argument("--subject", default="S01")
    p.add_argument("--arm", default="right")
    p.add_argument("--armband-orientation", default="LED towards the back of the hand")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("deploy", **kw,
                       help="train, build, install the model and start EMG control",
                       description="`orthosis train` on the sessions, then the package "
                                   "installed atomically (mpremote on --port, or into an "
                                   "emulated --flash folder) and EMG control started, now "
                                   "and at every boot. The device is reached first: a wrong "
                                   "port fails before training.")
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    device_args(p, or_else=("flash",))
    p.add_argument("--out", type=Path, required=True, help="training output folder")
    p.add_argument("--profile", default="esp32s3")
    p.add_argument("--flash", type=Path, help="an emulated board's flash folder")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser("clinic", **kw,
                       help="the clinic page: a whole session in the browser",
                       description="Serve the clinic page on this computer only "
                                   "(http://127.0.0.1:PORT): connect, status, the guided "
                                   "protocol with a large cue, live EMG and p_open, pause "
                                   "and redo, review, train, deploy, a short check of the "
                                   "model, the session history and the device's log. Files "
                                   "go under --workdir.")
    device_args(p, or_else=None)  # the page connects to the one it is given there
    p.add_argument("--flash", type=Path, help="the emulated board's flash folder (deploy)")
    p.add_argument("--workdir", type=Path,
                   help="sessions, models and checks (default: the user's data folder, "
                        "$XDG_DATA_HOME/orthosis/clinic, i.e. ~/.local/share/orthosis/clinic)")
    p.add_argument("--http-port", type=int, default=8765,
                   help="default 8765 (0: any free); one in use is exit 5, nothing made")
    p.add_argument("--profile", default="esp32s3")
    p.add_argument("--cycles", type=int, default=2, help="protocol cycles (default 2)")
    p.add_argument("--scale", type=float, default=1.0, help="stretch every phase by this")
    p.add_argument("--subject", default="S01")
    p.add_argument("--open", action="store_true", help="open the page in the browser")
    p.set_defaults(func=cmd_clinic)


def cmd_clinic(args: argparse.Namespace) -> int:
    from host.clinic.server import serve

    return serve(args)
