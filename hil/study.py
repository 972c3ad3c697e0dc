"""The clinic session end to end on the emulated orthosis: emulated stroke subjects A-D
(hil/subjects.py) trained with the guided protocol through the host link, then the
paper's four experiments, and the robustness conditions.

    python -m hil.study --out build/study

Per subject: (1) EMG control without the device operating (cues-only training, motor
off); (2) EMG control with the device operating (Table I training); (3) pick and place
with EMG control, arm off the table, the classifier from (2); (4) pick and place with
button control. Pick-and-place success comes from the plant (the hand opened wider than
the object, closed on it and held it, then let it go), never from labels.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.export import export_forest
from hil import demo
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from hil.serial_port import SerialPort
from hil.subjects import SubjectParams, SubjectStream, subjects
from host import labels as lb
from host import metrics, protocol
from host import session as sess
from host import train as tr
from host.datasets import CLOSE, OPEN, RELAX
from host.devlink import DeviceLink, SerialTransport
from host.firmware import use_firmware
from host.flash import build_image, install_emulated

use_firmware()
from core import features, myo  # noqa: E402

PAPER = {  # Tables II and III, and the peak tendon forces (N)
    "A": {"acc1": 85.2, "ev1": "11/18", "acc2": 93.6, "ev2": "16/18", "pp_emg": "6/13",
          "pp_button": "3/3", "f_button": 53.7, "f_emg": 59.6},
    "B": {"acc1": 90.1, "ev1": "10/16", "acc2": 83.4, "ev2": "4/16"},
    "C": {"acc1": 93.6, "ev1": "12/14", "acc2": 90.9, "ev2": "9/11", "pp_emg": "6/6",
          "pp_button": "5/5", "f_button": 58.6, "f_emg": 77.6},
    "D": {"acc1": 82.2, "ev1": "4/10"},
}
STROKE_MM = 20.0
OBJECT_MM = 10.0  # the object's width in tendon millimetres of finger opening
CLEARANCE_MM = 2.0
REACTION_S = 0.4  # pressing the button with the other hand after a cue
KEY = bytes(range(32))  # the clinic workstation's secret for these emulated devices


# ---------------------------------------------------------------- the emulated subject


class Screen:
    """What the subject sees: a cue per device time (scripted, or the host's protocol)."""

    def __init__(self) -> None:
        self.cue_at: Callable[[int], int] = lambda t: RELAX
        self.lifted_at: Callable[[int], float] = lambda t: 0.0


class SubjectSource:
    """The armband on an emulated subject: EMG generated live from the cue on the screen,
    the tendon state of the plant (closed loop) and the arm posture, handed to the
    emulated Myo as notifications at the armband's native timing."""

    def __init__(self, stream: SubjectStream, screen: Screen, plant: Plant, stroke_mm: float,
                 chunk: int = 4):
        self.stream = stream
        self.screen = screen
        self.plant = plant
        self.stroke = stroke_mm
        self.emg_mode = stream.mode
        self.rate_hz = stream.rate_hz
        self.t0_us: int | None = None
        self._k = 0  # samples generated
        self._chunk = chunk
        self.cues: list[int] = []

    def start(self, t0_us: int, requested_mode: int) -> None:
        if requested_mode != self.emg_mode:
            raise ValueError(f"subject generates EMG mode {self.emg_mode:#x}, firmware asked "
                             f"for {requested_mode:#x}")
        self.t0_us = int(t0_us)

    def _t(self, k: int) -> int:
        assert self.t0_us is not None
        return self.t0_us + round(k * 1e6 / self.rate_hz)

    def due(self, t_us: int) -> list[tuple[int, int, bytes]]:
        if self.t0_us is None:
            return []
        out: list[tuple[int, int, bytes]] = []
        per = 2 if self.emg_mode == myo.EMG_RAW else 1
        while self._t(self._k + self._chunk * per - 1) <= t_us:
            n = self._chunk * per
            times = [self._t(self._k + i) for i in range(n)]
            cue = np.array([self.screen.cue_at(t) for t in times])
            lifted = np.array([self.screen.lifted_at(t) for t in times])
            tendon = np.full(n, min(max(self.plant.x_mm / self.stroke, 0.0), 1.0))
            rows = self.stream.generate(cue, tendon, lifted).tolist()
            self.cues.extend(cue.tolist())
            for j in range(0, n, per):
                if per == 2:
                    payload = bytes(myo.encode_raw(rows[j], rows[j + 1]))
                    note = (times[j + 1], ((self._k + j) // 2) % 4, payload)
                else:
                    note = (times[j], 0, bytes(myo.encode_filtered(rows[j])))
                out.append(note)
            self._k += n
        return out


def effort(screen: Screen, delay_s: float = 0.35):
    """The subject's own voluntary effort on the plant, after the reaction delay."""
    d = round(delay_s * 1e6)

    def f(t_us: int) -> tuple[float, float]:
        c = screen.cue_at(t_us - d)
        return (0.3, 0.0) if c == OPEN else ((0.0, 0.4) if c == CLOSE else (0.0, 0.0))
    return f


def timeline(phases: list[tuple[int, float, float]], t0_us: int):
    """[(cue, seconds, arm lifted)] from t0 -> (cue_at, lifted_at, end_us, starts)."""
    starts, acc = [], t0_us
    for _, s, _ in phases:
        starts.append(acc)
        acc += round(s * 1e6)
    starts_a = np.array(starts)

    def idx(t: int) -> int:
        return int(np.searchsorted(starts_a, t, side="right") - 1)

    def cue_at(t: int) -> int:
        i = idx(t)
        return RELAX if i < 0 or t >= acc else phases[i][0]

    def lifted_at(t: int) -> float:
        i = idx(t)
        return 0.0 if i < 0 or t >= acc else phases[i][2]
    return cue_at, lifted_at, acc, starts


# ---------------------------------------------------------------- one subject's session


@dataclass
class SubjectResult:
    subject: str
    exp: dict[str, dict] = field(default_factory=dict)
    robustness: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class Session:
    """One emulated clinic session for one subject on one orthosis."""

    def __init__(self, subject: SubjectParams, out: Path, image: Path, seed: int = 0,
                 profile: str = "esp32s3"):
        self.subject = subject
        self.out = out
        self.image = image
        self.seed = seed
        self.profile = profile
        self.plant_params = PlantParams(spasticity=_spasticity(subject))
        self.stream = SubjectStream(subject, mode=myo.EMG_RAW, seed=seed)
        self.flash = out / "flash"
        self._boot = 0
        out.mkdir(parents=True, exist_ok=True)

    # -- plumbing ---------------------------------------------------------------------

    def _config(self, **kw) -> dict:
        c = demo.device_config(self.plant_params, STROKE_MM)
        c.update(kw)
        return c

    def _rig(self, screen: Screen, serial: SerialPort | None = None, **cfg) -> Rig:
        install_emulated(self.image, self.flash, None, self._config(**cfg))
        self._boot += 1
        plant = Plant(self.plant_params, seed=self.seed * 100 + self._boot)
        src = SubjectSource(self.stream, screen, plant, STROKE_MM)
        rig = Rig(self.flash, plant, src, profile=self.profile, serial=serial)  # type: ignore[arg-type]
        rig.effort = effort(screen)
        return rig

    # -- training: the guided protocol through the host link ----------------------------

    def record(self, name: str, operate: bool) -> Path:
        screen = Screen()
        port = SerialPort(pty=True)
        rig = self._rig(screen, port, mode="button" if not operate else "host",
                        actuate=operate)
        rig.max_speed = 8.0  # the host paces the tendon commands on device time
        phases = protocol.table1() if operate else protocol.cues_only()
        path = self.out / f"{name}.session.csv"
        path.unlink(missing_ok=True)
        out: list[RunResult] = []
        total = protocol.GuidedRecorder(None, phases, path, {}).duration_s  # type: ignore[arg-type]
        runner = threading.Thread(target=lambda: out.append(rig.run(total + 6.0)), daemon=True)
        runner.start()
        dev = DeviceLink(SerialTransport(port.path), key=KEY, timeout=20.0)
        try:
            rec = protocol.GuidedRecorder(
                dev, phases, path,
                {"subject": self.subject.id, "arm": "right", "name": name,
                 "armband_orientation": "LED towards the back of the hand",
                 "firmware_version": "emulated", "model_version": None,
                 "date": time.strftime("%Y-%m-%dT%H:%M:%S")},
                operate=operate, screen=lambda *a: None)
            screen.cue_at = lambda t: _cue_from(rec, phases, t)
            if not dev.wait_ready().provisioned:
                dev.provision(KEY)  # the clinic's first connection, over USB
            rec.run(timeout_s=300)
        finally:
            dev.close()
            runner.join(timeout=300)
        return path

    def train(self, session_path: Path, name: str):
        s = sess.read_session(session_path)
        rows, last = features.raw_to_frames(s.rec.emg.tolist())
        idx = np.asarray(last)
        X = np.asarray(rows, dtype=np.int64)
        y, scheme = lb.label(s.instruction[idx], s.device[idx])
        keep = y >= 0
        frames = tr.Frames(X=X[keep], y=y[keep].astype(int), t_s=s.rec.t_s[idx][keep],
                           emg_mode=myo.EMG_RAW)
        model = tr.train_forest(frames, n_estimators=10, max_depth=8, seed=self.seed)
        pkg = export_forest(model, self.out / f"package-{name}",
                            model_id=f"{self.subject.id}-{name}",
                            extra_manifest=demo.manifest_extra(), profile=self.profile,
                            train_data=(frames.X, frames.y))
        return pkg, scheme, int(keep.sum())

    # -- the experiments ------------------------------------------------------------------

    def run_cues(self, package: Path, phases: list[tuple[int, float, float]], *,
                 actuate: bool) -> tuple[RunResult, np.ndarray]:
        screen = Screen()
        install_emulated(self.image, self.flash, package, self._config(mode="emg"))
        rig = self._rig_keep(screen, actuate=actuate)
        t0 = round(demo.BOOT_TO_STREAM_S * 1e6) + 1_000_000
        cue_at, lifted_at, end, _ = timeline(phases, t0)
        screen.cue_at, screen.lifted_at = cue_at, lifted_at
        res = rig.run(end / 1e6 + 0.5)
        tel = res.telemetry
        keep = tel["t_us"] >= t0
        gt = metrics.intent_to_label(np.array([cue_at(int(t)) for t in tel["t_us"][keep]]))
        return res, gt

    def _rig_keep(self, screen: Screen, **cfg) -> Rig:
        """A rig on the flash as it is (package installed), config updated."""
        conf = json.loads((self.flash / "config.json").read_text())
        conf.update(cfg)
        (self.flash / "config.json").write_text(json.dumps(conf))
        self._boot += 1
        plant = Plant(self.plant_params, seed=self.seed * 100 + self._boot)
        src = SubjectSource(self.stream, screen, plant, STROKE_MM)
        rig = Rig(self.flash, plant, src, profile=self.profile)  # type: ignore[arg-type]
        rig.effort = effort(screen)
        return rig

    def score(self, res: RunResult, gt: np.ndarray, t0: int) -> dict:
        tel = res.telemetry
        keep = tel["t_us"] >= t0
        cmd = tel["command"][keep].astype(int)
        s = metrics.summary(cmd, gt, tel["t_us"][keep] / 1e6)
        return {"accuracy": 100 * s["accuracy"], "events": s["n_events"],
                "correct": s["n_correct"], "latency_s": s["median_latency_s"],
                "spurious_per_min": s["spurious_changes_per_min"],
                "peak_force_n": float(res.trace["tension_n"].max())}

    def pick_and_place(self, package: Path | None, attempts: int = 6, button: bool = False
                       ) -> dict:
        screen = Screen()
        if package is not None:
            install_emulated(self.image, self.flash, package, self._config(mode="emg"))
            rig = self._rig_keep(screen, mode="emg", actuate=True)
        else:
            rig = self._rig_keep(screen, mode="button", actuate=True)
        t0 = round(demo.BOOT_TO_STREAM_S * 1e6) + 1_000_000
        one = [(RELAX, 2.0, 0.0), (OPEN, 3.5, 0.6), (CLOSE, 2.5, 1.0), (CLOSE, 3.0, 1.0),
               (OPEN, 2.5, 1.0), (RELAX, 2.5, 0.3)]
        phases = one * attempts
        cue_at, lifted_at, end, starts = timeline(phases, t0)
        screen.cue_at, screen.lifted_at = cue_at, lifted_at
        tasks = [PickPlace(rig, starts[6 * k:6 * k + 6]) for k in range(attempts)]
        if button:  # the other hand holds the button while the subject means to open
            for k in range(attempts):
                s = starts[6 * k:6 * k + 6]
                for on, off in ((s[1], s[2]), (s[4], s[5])):
                    rig.at(on / 1e6 + REACTION_S, lambda r: setattr(r.plant, "button", True))
                    rig.at(off / 1e6 + REACTION_S, lambda r: setattr(r.plant, "button", False))
        res = rig.run(end / 1e6 + 0.5)
        ok = sum(t.success for t in tasks)
        reasons = [t.reason for t in tasks]
        return {"success": ok, "attempts": attempts, "reasons": reasons,
                "peak_force_n": float(res.trace["tension_n"].max())}


class PickPlace:
    """One pick-and-place attempt judged on the plant: open wider than the object by the
    end of the reach, the object gripped at the end of the transport, and let go (hand
    wider than the object again) during the release phase."""

    def __init__(self, rig: Rig, starts: list[int]):
        self.success = False
        self.reason = "not judged"
        self._ok = True
        reach, grasp, transport, release, back = starts[1], starts[2], starts[3], starts[4], \
            starts[5]
        rig.at(grasp / 1e6, self._offer)
        rig.at(release / 1e6, self._check_hold)
        for k in range(0, int((back - release) / 20_000)):
            rig.at((release + 20_000 * k) / 1e6, self._try_release)
        rig.at(back / 1e6, self._finish)

    def _fail(self, why: str) -> None:
        if self._ok:
            self._ok = False
            self.reason = why

    def _offer(self, rig: Rig) -> None:
        if not rig.plant.grasp_object(OBJECT_MM + CLEARANCE_MM) and self._ok:
            self._fail("hand not open wide enough to take the object")
        else:
            rig.plant.release_object()
            rig.plant.grasp_object(OBJECT_MM)

    def _check_hold(self, rig: Rig) -> None:
        if self._ok and not rig.plant.holding:
            self._fail("object not held through the transport")

    def _try_release(self, rig: Rig) -> None:
        if self._ok and rig.plant.object_mm is not None and \
                rig.plant.hand_mm >= OBJECT_MM + CLEARANCE_MM:
            rig.plant.release_object()
            self.success = True
            self.reason = "ok"

    def _finish(self, rig: Rig) -> None:
        if self._ok and not self.success:
            self._fail("object not let go")
        rig.plant.release_object()


def _cue_from(rec: protocol.GuidedRecorder, phases, t: int) -> int:
    if not rec.starts:
        return RELAX
    codes = {"relax": RELAX, "open": OPEN, "close": CLOSE}
    k = int(np.searchsorted(np.array(rec.starts), t, side="right") - 1)
    end = rec.starts[-1] + round(phases[-1].seconds * 1e6)
    if k < 0 or t >= end:
        return RELAX
    return codes[phases[k].instruction]


def _spasticity(s: SubjectParams) -> float:
    """The hand's flexion tone in the plant: the finger flexors' MAS score."""
    return float(s.mas_flexor[2])


def cue_test(open_s: float = 4.0, other_s: float = 4.0, cycles: int = 9,
             alternate_close: bool = True) -> list[tuple[int, float, float]]:
    phases = [(RELAX, 3.0, 0.0)]
    for k in range(cycles):
        phases.append((OPEN, open_s, 0.0))
        phases.append(((CLOSE if (alternate_close and k % 2) else RELAX), other_s, 0.0))
    return phases


def run_subject(subject: SubjectParams, out: Path, image: Path, seed: int = 0) -> SubjectResult:
    s = Session(subject, out, image, seed=seed)
    r = SubjectResult(subject.id)
    t0 = round(demo.BOOT_TO_STREAM_S * 1e6) + 1_000_000
    # (1) without the device operating
    path1 = s.record("cues", operate=False)
    pkg1, scheme1, n1 = s.train(path1, "cues")
    res, gt = s.run_cues(pkg1.dir, cue_test(alternate_close=True), actuate=False)
    r.exp["1"] = {**s.score(res, gt, t0), "labels": scheme1, "train_frames": n1}
    # (2) with the device operating, Table I training
    path2 = s.record("table1", operate=True)
    pkg2, scheme2, n2 = s.train(path2, "table1")
    res, gt = s.run_cues(pkg2.dir, cue_test(alternate_close=False), actuate=True)
    r.exp["2"] = {**s.score(res, gt, t0), "labels": scheme2, "train_frames": n2}
    # (3), (4) pick and place
    r.exp["3"] = s.pick_and_place(pkg2.dir)
    r.exp["4"] = s.pick_and_place(None, button=True)
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("build/study"))
    ap.add_argument("--subjects", default="ABCD")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    image = build_image("emu", args.out / "image")
    results = []
    for sid in args.subjects:
        t = time.perf_counter()
        res = run_subject(subjects()[sid], args.out / sid, image, seed=args.seed)
        results.append(res)
        print(f"subject {sid}: {json.dumps(res.exp, default=str)} "
              f"({time.perf_counter() - t:.0f} s)", file=sys.stderr)
    (args.out / "study.json").write_text(json.dumps([r.__dict__ for r in results], indent=1,
                                                    default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
