"""An emulated orthosis on a patient, for `orthosis clinic` (or any host command) to talk
to as it would to a real one: the firmware in the rig at the host's wall-clock pace
(`max_speed` 1), its USB port a pty, an emulated stroke subject (hil/subjects.py) wearing
the armband and following the cues on the clinic page, as a patient looks at the screen:
the subject reads what the page's big cue shows (`GET /api/cue`, a few times a second),
with a reaction time, and never learns the protocol's schedule any other way.

A model install into the emulated flash restarts the board (a short power cycle), as
mpremote's reset does a real board at the end of `host.flash.install_device`.

    python -m hil.clinic_device --subject C --watch http://127.0.0.1:8765/
    # prints the port: orthosis clinic --port /dev/pts/N --flash build/clinic-device/flash
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import urllib.request
from pathlib import Path

from hil import demo, study
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from hil.serial_port import SerialPort
from hil.subjects import SubjectStream, subjects
from host.datasets import CLOSE, OPEN, RELAX
from host.firmware import use_firmware
from host.flash import build_image, install_emulated

use_firmware()
from core import modelpkg, myo  # noqa: E402

CUES = {"open": OPEN, "close": CLOSE, "relax": RELAX}
LOOK_S = 0.05  # how often the subject looks at the screen
RESET_OFF_S = 0.3  # the board dark between the install and its restart


class PageWatcher:
    """The subject's eyes: the cue the clinic page shows, polled over HTTP."""

    def __init__(self, url: str):
        self.url = url.rstrip("/") + "/api/cue"
        self.cue = RELAX
        self.seen: list[str] = []  # every distinct cue in the order it appeared
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._look, daemon=True)

    def start(self) -> PageWatcher:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _look(self) -> None:
        while not self._stop.wait(LOOK_S):
            try:
                with urllib.request.urlopen(self.url, timeout=1.0) as r:
                    cue = json.loads(r.read())["cue"]
            except (OSError, ValueError, KeyError):
                continue  # the page is not up (yet): the subject waits, relaxed
            self.cue = CUES.get(cue, RELAX)
            if not self.seen or self.seen[-1] != cue:
                self.seen.append(cue)


class _Source(study.SubjectSource):
    """The subject's armband; after a board restart the armband streams anew."""

    def start(self, t0_us: int, requested_mode: int) -> None:
        super().start(t0_us, requested_mode)
        self._k = 0


class ClinicDevice:
    """The rig, its pty and the subject; `start(seconds)` powers it on in a thread."""

    def __init__(self, workdir: Path, subject: str = "C", seed: int = 3,
                 stroke_mm: float = study.STROKE_MM, max_speed: float = 1.0,
                 key: bytes | None = None):
        self.workdir = Path(workdir)
        self.flash = self.workdir / "flash"
        image = build_image("emu", self.workdir / "image")
        sp = subjects()[subject]
        params = PlantParams(spasticity=float(sp.mas_flexor[2]))
        cfg = demo.device_config(params, stroke_mm)
        cfg.update(mode="button")  # a new device: no model yet
        # key: the clinic's secret, given in maintenance mode (hil/maintenance.py) before
        install_emulated(image, self.flash, None, cfg, key=key)
        self.port = SerialPort(pty=True)
        assert self.port.path is not None
        self.path: str = self.port.path
        self.screen = study.Screen()
        self.plant = Plant(params, seed=seed)
        src = _Source(SubjectStream(sp, mode=myo.EMG_RAW, seed=seed), self.screen,
                      self.plant, stroke_mm)
        self.rig = Rig(self.flash, self.plant, src, serial=self.port,  # type: ignore[arg-type]
                       max_speed=max_speed)
        self.rig.effort = study.effort(self.screen)
        self.watcher: PageWatcher | None = None
        self.result: RunResult | None = None
        self.restarts = 0
        self._stop = threading.Event()
        self._model = self._model_id()

    def watch(self, url: str) -> None:
        """The subject looks at the page at `url` from now on."""
        self.watcher = PageWatcher(url).start()
        watcher = self.watcher
        self.screen.cue_at = lambda t: watcher.cue

    def _model_id(self) -> str | None:
        try:
            m = json.loads((self.flash / modelpkg.PACKAGE_DIR / "manifest.json").read_text())
            return str(m.get("model_id"))
        except (OSError, ValueError):
            return None

    def _watch_installs(self) -> None:
        while not self._stop.wait(0.2):
            model = self._model_id()
            if model != self._model:
                self._model = model
                self.restarts += 1
                self.rig.power_cut(self.rig.plant.t_us / 1e6 + 0.05, RESET_OFF_S)

    def start(self, seconds: float) -> ClinicDevice:
        def run() -> None:
            self.result = self.rig.run(seconds)
        threading.Thread(target=run, daemon=True).start()
        threading.Thread(target=self._watch_installs, daemon=True).start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.watcher is not None:
            self.watcher.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="C", choices=sorted(subjects()))
    ap.add_argument("--workdir", type=Path, default=Path("build/clinic-device"))
    ap.add_argument("--watch", default="http://127.0.0.1:8765/",
                    help="the clinic page the subject looks at")
    ap.add_argument("--minutes", type=float, default=60.0, help="how long the device runs")
    args = ap.parse_args(argv)
    dev = ClinicDevice(args.workdir, args.subject)
    dev.watch(args.watch)
    dev.start(args.minutes * 60)
    print(f"emulated orthosis on {dev.path}, subject {args.subject} watching {args.watch}\n"
          f"  orthosis clinic --port {dev.path} --flash {dev.flash}", flush=True)
    try:
        while dev.result is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    dev.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
