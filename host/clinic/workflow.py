"""What the clinic page does, one therapist session: connect, status, the guided protocol,
review, train, deploy, a short check, history and the device's log. Nothing here is a
second implementation: the link is host.devlink, the protocol host.protocol's
GuidedRecorder and CueCheck, status/log/deploy host.cli_device, training `orthosis
train` itself (host.cli), so the page and the CLI behave alike on a real or an emulated
device.

Long steps (recording, training, deploying, checking) run one at a time on a worker
thread; the page polls `snapshot()` (through the server's websocket) to show them.
"""

from __future__ import annotations

import json
import os
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from host import cli_device, eventlog, protocol
from host.devlink import MODE_NAMES, DeviceLink, LinkError
from host.firmware import use_firmware

use_firmware()
from core import faults  # noqa: E402

LIVE_FRAMES = 50 * 10  # 10 s of telemetry at 50 Hz for the live traces


def default_workdir() -> Path:
    """Where the clinic keeps its sessions, models and checks unless told (--workdir): the
    user's data folder (XDG: $XDG_DATA_HOME/orthosis/clinic, ~/.local/share/orthosis/clinic
    by default), as a product keeps patient data: not in the folder the command happens
    to be started from (a source checkout, whose lint and git would see generated code)."""
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "share"
    return root / "orthosis" / "clinic"


@dataclass
class Task:
    """The step running (or last run) on the worker thread."""

    kind: str  # record | train | deploy | check
    status: str = "running"  # running | done | failed | stopped
    message: str = ""
    started: float = field(default_factory=time.time)
    result: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "status": self.status, "message": self.message,
                "seconds": round(time.time() - self.started, 1), "result": self.result}


class ClinicError(Exception):
    """A request the page cannot do now: the message says what to do instead."""


class Clinic:
    def __init__(self, workdir: Path, key_file: Path, *, port: str | None = None,
                 ble: str | None = None, flash: Path | None = None, profile: str = "esp32s3",
                 cycles: int = 2, scale: float = 1.0, subject: str = "S01",
                 timeout: float = 5.0):
        self.workdir = Path(workdir)
        self.key_file = Path(key_file)
        self.port, self.ble, self.flash = port, ble, flash
        self.profile, self.cycles, self.scale, self.subject = profile, cycles, scale, subject
        self.timeout = timeout
        self.dev: DeviceLink | None = None
        self.task: Task | None = None
        self.recorder: protocol.GuidedRecorder | None = None
        self.checker: protocol.CueCheck | None = None
        self.control = protocol.Control()
        self.status: dict[str, Any] = {}
        self.messages: deque[dict[str, Any]] = deque(maxlen=50)
        self.live: deque[list[float]] = deque(maxlen=LIVE_FRAMES)
        self.seq = 0  # telemetry frames seen: the page asks for those after its last
        self.last_session: str | None = None
        self.last_model: str | None = None
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        # sessions/, models/, checks/ under workdir are made by the first write to each

    def _folder(self, sub: str) -> Path:
        """workdir/sub, made now: something is about to be written there."""
        d = self.workdir / sub
        d.mkdir(parents=True, exist_ok=True)
        return d

    # ------------------------------------------------------------------ small helpers

    def say(self, text: str, level: str = "info") -> None:
        # at: when, in ms since the epoch: the page merges these with its own in time order
        self.messages.append({"t": time.strftime("%H:%M:%S"), "at": time.time() * 1000,
                              "level": level, "text": text})

    def _need_device(self) -> DeviceLink:
        if self.dev is None or self.dev.error is not None:
            raise ClinicError("connect to the device first")
        return self.dev

    def _busy(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def _start(self, kind: str, job: Callable[[Task], None]) -> Task:
        with self._lock:
            if self._busy():
                assert self.task is not None
                raise ClinicError(f"wait for the {self.task.kind} to finish (or stop it)")
            task = Task(kind)
            self.task = task

            def run() -> None:
                try:
                    job(task)
                    if task.status == "running":
                        task.status = "done"
                except protocol.Stopped as e:
                    task.status, task.message = "stopped", str(e)
                except (LinkError, ClinicError, TimeoutError, OSError, ValueError) as e:
                    task.status, task.message = "failed", str(e)
                except Exception as e:  # a bug: the page says so, the log has the trace
                    traceback.print_exc()
                    task.status, task.message = "failed", f"internal error: {e!r}"
                self.say(f"{kind}: {task.status}" + (f": {task.message}" if task.message
                                                     else ""),
                         "error" if task.status == "failed" else "info")
                try:
                    self.refresh_status()
                except (LinkError, ClinicError):
                    pass
            self._worker = threading.Thread(target=run, name=f"clinic-{kind}", daemon=True)
            self._worker.start()
            return task

    # ------------------------------------------------------------------------ connect

    def connect(self, port: str | None = None, ble: str | None = None) -> dict[str, Any]:
        with self._lock:
            if self._busy():
                raise ClinicError("a step is running: wait for it before reconnecting")
            self.disconnect()
            self.port, self.ble = (port or None), (ble or None)
            key = (cli_device.key_file(self.key_file, create=False)
                   if self.key_file.exists() else None)
            dev = cli_device.open_link(self.port, self.ble, key, self.timeout)
            try:
                info = dev.wait_ready()
                if not info.provisioned:
                    if self.ble:
                        raise ClinicError("this device has no secret yet: connect it over "
                                          "USB once to provision it")
                    if MODE_NAMES.get(info.mode) != "maintenance":
                        raise ClinicError("this device has no secret yet: switch it off, "
                                          "hold its button while switching it on "
                                          "(maintenance), then connect again")
                    cli_device.provision(dev, self.key_file)
                    self.say(f"device provisioned with {self.key_file}: switch it off and "
                             "on again (without the button) to use it")
                elif key is None:
                    raise ClinicError(f"the device is provisioned but {self.key_file} is "
                                      "missing: start the clinic with its --key-file")
            except BaseException:
                dev.close()
                raise
            dev.on_telemetry = self._on_telemetry
            self.dev = dev
            self.say(f"connected to {self.port or self.ble}")
            return self.refresh_status(fetch_log=True)

    def disconnect(self) -> None:
        if self.dev is not None:
            dev, self.dev = self.dev, None
            dev.close()

    def _on_telemetry(self, rec: tuple) -> None:
        # t_s, p_open, filtered p_open (2x median), command, mode, faults, x mm, force N,
        # then the frame's 8 features psi_t (the 50 Hz envelope the forest sees)
        self.live.append([rec[0] / 1e6, rec[2], rec[3], rec[4], rec[5], rec[6],
                          rec[7] / 100.0, rec[8] / 10.0, *rec[12:20]])
        self.seq += 1

    def refresh_status(self, fetch_log: bool = False) -> dict[str, Any]:
        dev = self._need_device()
        log_text = dev.fetch_log() if fetch_log else ""
        st = cli_device.device_status(dev, log_text)
        if st.armband_battery is None:  # only the log says it: keep what it said last
            st.armband_battery = self.status.get("armband_battery")
        st.armband = st.armband or self.status.get("armband", "")
        self.status = {**st.__dict__, "lines": st.lines(),
                       "connection": self.port or self.ble}
        return self.status

    # ---------------------------------------------------------------------- protocol

    def start_record(self, kind: str = "table1") -> Task:
        dev = self._need_device()
        if kind not in ("table1", "cues"):
            raise ClinicError(f"unknown protocol {kind!r}: table1 or cues")
        operate = kind == "table1"
        phases = (protocol.table1(self.cycles, self.scale) if operate
                  else protocol.cues_only(self.cycles, self.scale))
        name = f"{self.subject}-{time.strftime('%Y%m%d-%H%M%S')}-{kind}"
        path = self.workdir / "sessions" / f"{name}.session.csv"
        info = dev.info
        meta = {"subject": self.subject, "arm": "right",
                "armband_orientation": "LED towards the back of the hand",
                "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "firmware_version": f"link v{info.version}" if info else None,
                "model_version": (info.model or None) if info else None}
        self.control = protocol.Control()
        rec = protocol.GuidedRecorder(dev, phases, path, meta, operate=operate,
                                      screen=lambda *a: None, control=self.control)

        def job(task: Task) -> None:
            self._folder("sessions")
            rec.run(timeout_s=rec.duration_s * 4 + 120)
            self.last_session = path.name
            task.result = {"session": path.name, "rows": rec.rows, "redone": rec.state.redone}
            task.message = f"wrote {path.name} ({rec.rows} rows)"
        self.recorder, self.checker = rec, None
        return self._start("record", job)

    def pause(self) -> None:
        self.control.pause()

    def resume(self) -> None:
        self.control.resume()

    def redo(self) -> None:
        self.control.redo_phase()

    def stop(self) -> None:
        self.control.stop()

    # ------------------------------------------------------------------------ review

    def review(self, name: str | None = None) -> dict[str, Any]:
        """The recorded session, for a look before training: what was recorded per cue,
        and the 50 Hz envelope of the 8 channels with the instruction (a few hundred
        points)."""
        import numpy as np

        from host import evaluate as ev
        from host import labels as lb
        from host import session as se

        name = name or self.last_session
        if not name:
            raise ClinicError("record a session first")
        s = se.read_session(self._session_path(name))
        fr = ev.session_frames(s)
        step = max(1, len(fr.t_s) // 400)
        per = {lb.INSTRUCTION_NAMES[int(c)]: round(float(np.sum(s.instruction == c))
                                                   / s.rec.rate_hz, 1)
               for c in np.unique(s.instruction)}
        return {"name": name, "subject": s.subject, "duration_s": round(s.rec.duration_s, 1),
                "rows": len(s), "protocol": s.meta.get("protocol"),
                "with_device": s.has_device, "seconds_per_instruction": per,
                "labelled_frames": int(fr.labelled.sum()), "frames": len(fr.t_s),
                "open_frames": int(np.sum(fr.labels == 1)),
                "t": np.round(fr.t_s[::step], 2).tolist(),
                "emg": fr.X[::step].astype(int).T.tolist(),
                "labels": fr.labels[::step].astype(int).tolist()}

    def _session_path(self, name: str) -> Path:
        path = (self.workdir / "sessions" / Path(name).name)
        if not path.is_file():
            raise ClinicError(f"{name}: no such session in {self.workdir / 'sessions'}")
        return path

    # ------------------------------------------------------------------------- train

    def start_train(self, name: str | None = None) -> Task:
        from host import cli

        name = name or self.last_session
        if not name:
            raise ClinicError("record a session first")
        session = self._session_path(name)
        out = self.workdir / "models" / name.removesuffix(".session.csv")
        args = cli.parser().parse_args(["train", str(session), "--out", str(out),
                                        "--profile", self.profile, "--force", "-q"])

        def job(task: Task) -> None:
            try:
                cli.cmd_train(args)  # `orthosis train` itself
            except cli.Refused as e:
                raise ClinicError(f"training refused: {e}") from None
            rep = json.loads((out / "report.json").read_text())
            th = rep["thresholds"]
            self.last_model = out.name
            task.result = {"model": out.name, "model_id": rep["model_id"],
                           "l_open": th["l_open"], "l_close": th["l_close"],
                           "cv": th["chosen"], "figures": [f"models/{out.name}/{f}" for f in
                                                           ("grid.png", "cv-1.png")]}
            c = th["chosen"]
            task.message = (f"{rep['model_id']}: L_O {th['l_open']:.2f}, L_C "
                            f"{th['l_close']:.2f}; cross-validated {c['correct']}/"
                            f"{c['events']} correct events")
        return self._start("train", job)

    # ------------------------------------------------------------------------ deploy

    def start_deploy(self, model: str | None = None) -> Task:
        model = model or self.last_model
        if not model:
            raise ClinicError("train a model first")
        self._need_device()
        out = self.workdir / "models" / Path(model).name
        package = out / "package"
        if not (package / "manifest.json").is_file():
            raise ClinicError(f"{model}: no model package (train it again)")
        if self.ble and self.flash is None:
            raise ClinicError("installing a model needs USB: connect over the cable")
        model_id = json.loads((package / "manifest.json").read_text())["model_id"]

        def job(task: Task) -> None:
            task.message = "installing"
            if self.flash is None:  # mpremote needs the port to itself
                self.disconnect()
            cli_device.install(package, port=self.port, flash=self.flash,
                               profile=self.profile, image_dir=out / "image")
            if self.dev is None:
                self.connect(self.port, self.ble)
            dev = self._need_device()
            task.message = "waiting for the device to restart with the new model"
            cli_device.wait_for_model(dev, model_id)
            cli_device.start_emg(dev)
            st = self.refresh_status(fetch_log=True)
            task.result = {"model_id": model_id, "mode": st["mode"]}
            task.message = f"{model_id} running; mode {st['mode']}"
        return self._start("deploy", job)

    # ------------------------------------------------------------------------- check

    def start_check(self, cycles: int = 2) -> Task:
        dev = self._need_device()
        if not (dev.info and dev.info.model):
            raise ClinicError("deploy a model first: the device has none")
        self.control = protocol.Control()
        chk = protocol.CueCheck(dev, protocol.check_phases(cycles, self.scale),
                                control=self.control)

        def job(task: Task) -> None:
            score = chk.run(timeout_s=chk.duration_s * 4 + 60)
            info = dev.info
            name = f"{time.strftime('%Y%m%d-%H%M%S')}-check.json"
            rec = {"model_id": info.model if info else None, "date": time.strftime(
                "%Y-%m-%dT%H:%M:%S%z"), **score}
            (self._folder("checks") / name).write_text(json.dumps(rec, indent=1) + "\n")
            task.result = rec
            task.message = (f"{score['n_correct']}/{score['n_events']} correct events, "
                            f"accuracy {100 * score['accuracy']:.0f} %")
        self.checker, self.recorder = chk, None
        return self._start("check", job)

    # ------------------------------------------------------------------ history, log

    def history(self) -> dict[str, Any]:
        sessions = []
        for p in sorted((self.workdir / "sessions").glob("*.session.csv")):
            sessions.append({"name": p.name, "bytes": p.stat().st_size,
                             "date": time.strftime("%Y-%m-%d %H:%M",
                                                   time.localtime(p.stat().st_mtime))})
        models = []
        for p in sorted((self.workdir / "models").glob("*/report.json")):
            rep = json.loads(p.read_text())
            c = rep["thresholds"]["chosen"]
            models.append({"name": p.parent.name, "model_id": rep["model_id"],
                           "l_open": rep["thresholds"]["l_open"],
                           "l_close": rep["thresholds"]["l_close"],
                           "cv": f"{c['correct']}/{c['events']}"})
        checks = []
        for p in sorted((self.workdir / "checks").glob("*.json")):
            j = json.loads(p.read_text())
            checks.append({"name": p.name, "model_id": j.get("model_id"),
                           "correct": f"{j['n_correct']}/{j['n_events']}",
                           "accuracy": j["accuracy"]})
        return {"sessions": sessions, "models": models, "checks": checks}

    def event_log(self) -> list[dict[str, Any]]:
        dev = self._need_device()
        if self._busy():  # a fetch is many requests: not while a protocol needs the link
            raise ClinicError("the log is fetched between steps: wait for this one to end")
        recs = eventlog.records(dev.fetch_log().splitlines())
        return [{"boot": r.boot, "t_s": round(r.t_ms / 1000, 3), "level": r.level,
                 "code": r.code, "text": r.text} for r in recs]

    # ------------------------------------------------------------------- the screen

    def cue(self) -> dict[str, Any]:
        """What the big cue shows now (relax when nothing runs)."""
        runner = self.recorder or self.checker
        busy = self._busy() and self.task is not None and self.task.kind in ("record",
                                                                             "check")
        if runner is None or not busy:
            return {"cue": "relax", "status": "idle", "note": "", "seconds_left": 0.0,
                    "progress": 0.0, "phase": -1, "phases": 0}
        st = runner.state
        cue = st.cue if st.status == "running" else "relax"
        return {**st.as_dict(), "cue": cue, "next": st.cue, "phases": len(runner.phases)}

    def snapshot(self, since: int = 0) -> dict[str, Any]:
        frames = list(self.live)
        new = min(len(frames), max(0, self.seq - since))
        dev = self.dev
        connected = dev is not None and dev.error is None
        if dev is not None and dev.error is not None:
            self.status = {**self.status, "lost": str(dev.error)}
        last = frames[-1] if frames else None
        lo = (self.status.get("model") or {}).get("l_open")
        lc = (self.status.get("model") or {}).get("l_close")
        return {
            "connected": connected, "status": self.status,
            "live_mode": MODE_NAMES.get(int(last[4]), "?") if last else None,
            "live_faults": faults.names(int(last[5])) if last else [],
            "thresholds": {"l_open": lo, "l_close": lc},
            "task": self.task.as_dict() if self.task else None,
            "screen": self.cue(), "score": self.checker.score if self.checker else None,
            "seq": self.seq, "frames": frames[len(frames) - new:] if new else [],
            "messages": list(self.messages)[-8:],
            "last_session": self.last_session, "last_model": self.last_model,
            "defaults": {"port": self.port, "ble": self.ble},
        }
