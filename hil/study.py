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
import bisect
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from codegen.export import export_forest
from hil import demo
from hil.plant import Plant, PlantParams
from hil.rig import Rig, RunResult
from hil.serial_port import SerialPort
from hil.subjects import SubjectParams, SubjectStream, subjects
from host import evaluate as ev
from host import metrics, protocol, report
from host import session as sess
from host import thresholds as th
from host.datasets import CLOSE, OPEN, RELAX
from host.devlink import DeviceLink, SerialTransport
from host.firmware import use_firmware
from host.flash import build_image, install_emulated
from host.package import manifest_extra

use_firmware()
from core import config, myo  # noqa: E402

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
PROTOCOL_START_US = 4_000_000  # device time the guided protocol starts at, in the emulator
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
        # the host runs on wall time beside a rig 8x faster: a 3 s lease would be 0.4 s of
        # the host's, less than a loaded machine can promise; the lease is not studied here
        c["host_lease_ms"] = 20000
        c.update(kw)
        return c

    def _rig(self, screen: Screen, serial: SerialPort | None = None, *,
             package: Path | None = None, **cfg) -> Rig:
        """Install firmware, `package` (or keep the current one) and config; power on."""
        # the clinic provisioned the device once, in maintenance mode (hil/maintenance.py)
        install_emulated(self.image, self.flash, package, self._config(**cfg), key=KEY)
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
                        actuate=operate, stream_raw=True)
        rig.max_speed = 8.0  # leaves the host time to join before the protocol starts
        phases = protocol.table1() if operate else protocol.cues_only()
        path = self.out / f"{name}.session.csv"
        path.unlink(missing_ok=True)
        out: list[RunResult] = []
        total = sum(p.seconds for p in phases)
        runner = threading.Thread(target=lambda: out.append(
            rig.run(PROTOCOL_START_US / 1e6 + total + 1.0)), daemon=True)
        runner.start()
        dev = DeviceLink(SerialTransport(port.path), key=KEY, timeout=20.0)
        try:
            rec = protocol.GuidedRecorder(
                dev, phases, path,
                {"subject": self.subject.id, "arm": "right", "name": name,
                 "armband_orientation": "LED towards the back of the hand",
                 "firmware_version": "emulated", "model_version": None,
                 "date": time.strftime("%Y-%m-%dT%H:%M:%S")},
                operate=operate, screen=lambda *a: None, start_tick=PROTOCOL_START_US)
            screen.cue_at = lambda t: _cue_from(rec, phases, t)
            dev.wait_ready()
            rec.run(timeout_s=300)
        finally:
            dev.close()
            runner.join(timeout=300)
        return path

    def train(self, session_path: Path, name: str):
        """The workbench's own training: labels (Table I or plain), the forest within the
        profile's limits, L_O / L_C chosen by cross-validation over the session's cycles."""
        session = sess.read_session(session_path)
        frames = ev.session_frames(session)
        trained = th.train([frames], th.Limits.for_profile(self.profile), seed=self.seed,
                           progress=False)
        X = frames.X[frames.labelled]
        y = frames.labels[frames.labelled].astype(np.int64)
        pkg = export_forest(trained.model, self.out / f"package-{name}",
                            model_id=f"{self.subject.id}-{name}", profile=self.profile,
                            train_data=(X, y),
                            extra_manifest=manifest_extra(myo.EMG_RAW, trained.l_open,
                                                          trained.l_close,
                                                          {"sessions": [name]}))
        return pkg, frames.scheme, int(frames.labelled.sum()), (trained.l_open, trained.l_close)

    def redon(self, rotation: float) -> None:
        """The armband comes off and goes back on, rotated by `rotation` electrodes."""
        self.stream = SubjectStream(self.subject, mode=myo.EMG_RAW, seed=self.seed + 1000,
                                    rotation=rotation)

    # -- the experiments ------------------------------------------------------------------

    def run_cues(self, package: Path, phases: list[tuple[int, float, float]], *,
                 actuate: bool, unscored_s: float = 0.0) -> Trial:
        """A cued test on the device in EMG mode; scored from `unscored_s` into it."""
        screen = Screen()
        rig = self._rig(screen, package=package, mode="emg", actuate=actuate)
        t0 = round(demo.BOOT_TO_STREAM_S * 1e6) + 1_000_000
        cue_at, lifted_at, end, _ = timeline(phases, t0)
        screen.cue_at, screen.lifted_at = cue_at, lifted_at
        res = rig.run(end / 1e6 + 0.5)
        return Trial(res, cue_at, t0 + round(unscored_s * 1e6))

    def pick_and_place(self, package: Path | None, attempts: int = 6, button: bool = False,
                       figure: Path | None = None, title: str = "") -> dict:
        screen = Screen()
        rig = self._rig(screen, package=package, mode="emg" if package else "button",
                        actuate=True)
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
        tel = res.telemetry
        reach = np.zeros(len(tel), dtype=bool)
        for k in range(attempts):
            reach |= (tel["t_us"] >= starts[6 * k + 1]) & (tel["t_us"] < starts[6 * k + 2])
        opened = float(np.mean(tel["command"][reach] == 1)) if reach.any() else 0.0
        out = {"success": ok, "attempts": attempts, "reasons": reasons,
               "open_command_share_in_reach": opened,
               "peak_force_n": float(res.trace["tension_n"].max())}
        if figure is not None:  # the paper's Fig. 6: force against time, per attempt's cues
            names = {RELAX: "relax", OPEN: "open", CLOSE: "close"}
            spans = [(starts[k] / 1e6, (starts[k + 1] if k + 1 < len(starts) else end) / 1e6,
                      names[phases[k][0]]) for k in range(len(phases))]
            tr = res.trace
            out["figure"] = str(report.force_figure(
                figure, t_s=tr["t_us"] / 1e6, force_n=tr["tension_n"], x_mm=tr["x_mm"],
                phases=spans, soft_n=config.DEFAULTS["force_soft_n"],
                hard_n=config.DEFAULTS["force_hard_n"],
                title=title + f": {ok}/{attempts} tasks, peak {out['peak_force_n']:.0f} N"))
        return out


@dataclass
class Trial:
    """One cued test run and how to score it."""

    res: RunResult
    cue_at: Callable[[int], int]
    t_from: int

    @cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        tel = self.res.telemetry
        keep = tel["t_us"] >= self.t_from
        t = tel["t_us"][keep]
        return {
            "t_s": t / 1e6,
            "gt": metrics.intent_to_label(np.array([self.cue_at(int(x)) for x in t])),
            "cmd": tel["command"][keep].astype(int),
            "p_open2": tel["p_open2"][keep],
            "emg": np.stack([tel[f"e{i}"][keep] for i in range(8)], axis=1),
        }

    def score(self) -> dict:
        return dict(self._score)  # a copy: callers add and drop keys

    @cached_property
    def _score(self) -> dict:
        a = self.arrays
        s = metrics.summary(a["cmd"], a["gt"], a["t_s"])
        return {"accuracy": 100 * s["accuracy"], "events": s["n_events"],
                "correct": s["n_correct"], "latency_s": s["median_latency_s"],
                "spurious_per_min": s["spurious_changes_per_min"],
                "peak_force_n": float(self.res.trace["tension_n"].max()),
                "event_list": [{"t_s": float(a["t_s"][e.event.index]),
                                "label": "open" if e.event.label else "close",
                                "correct": bool(e.correct)}
                               for e in metrics.correct_events(a["cmd"], a["gt"],
                                                               a["t_s"]).results]}

    def figure(self, path: Path, title: str, l_open: int, l_close: int) -> Path:
        a = self.arrays
        return report.trace_figure(path, t_s=a["t_s"], labels=a["gt"], command=a["cmd"],
                                   p_open2=a["p_open2"], emg_t=a["t_s"], emg=a["emg"],
                                   events=self._score["event_list"], l_open=l_open,
                                   l_close=l_close, title=title,
                                   emg_unit="50 Hz envelope: sum of |x| over 40 samples")

    def confusion_figure(self, path: Path, title: str) -> Path:
        a = self.arrays
        return report.confusion_figure(path, metrics.confusion(a["cmd"], a["gt"]), title)


class PickPlace:
    """One pick-and-place attempt judged on the plant: open wider than the object by the
    end of the reach, the object gripped at the end of the transport, and let go (hand
    wider than the object again) during the release phase."""

    def __init__(self, rig: Rig, starts: list[int]):
        self.success = False
        self.reason = "not judged"
        self._ok = True
        grasp, release, back = starts[2], starts[4], starts[5]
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
        if rig.plant.hand_mm < OBJECT_MM + CLEARANCE_MM:
            self._fail("hand not open wide enough to take the object")
        else:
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


_CODES = {"relax": RELAX, "open": OPEN, "close": CLOSE}


def _cue_from(rec: protocol.GuidedRecorder, phases, t: int) -> int:
    """The cue the recorder's schedule shows at device time t (relax outside it)."""
    starts = rec.starts
    if not starts or t < starts[0]:
        return RELAX
    k = bisect.bisect_right(starts, t) - 1
    if t >= starts[-1] + round(phases[-1].seconds * 1e6):
        return RELAX
    return _CODES[phases[k].instruction]


def _spasticity(s: SubjectParams) -> float:
    """The hand's flexion tone in the plant: the finger flexors' MAS score."""
    return float(s.mas_flexor[2])


def cue_test(open_s: float = 4.0, other_s: float = 4.0, cycles: int = 9,
             alternate_close: bool = True, close_every: bool = False
             ) -> list[tuple[int, float, float]]:
    """Open cues separated by relax (or, alternately or always, close) cues: 2 events a
    cycle, 18 for the default 9 cycles (the paper's subjects had 10 to 18)."""
    phases = [(RELAX, 3.0, 0.0)]
    for k in range(cycles):
        phases.append((OPEN, open_s, 0.0))
        close = close_every or (alternate_close and k % 2)
        phases.append(((CLOSE if close else RELAX), other_s, 0.0))
    return phases


def run_subject(subject: SubjectParams, out: Path, image: Path, seed: int = 0,
                robustness: bool = True) -> SubjectResult:
    s = Session(subject, out, image, seed=seed)
    r = SubjectResult(subject.id)
    sid = subject.id
    # (1) without the device operating: cues-only training, motor off in the test
    pkg1, scheme1, n1, th1 = s.train(s.record("cues", operate=False), "cues")
    trial = s.run_cues(pkg1.dir, cue_test(alternate_close=True), actuate=False)
    r.exp["1"] = {**trial.score(), "labels": scheme1, "train_frames": n1, "thresholds": th1,
                  "figure": str(trial.figure(out / "exp1.png", f"Subject {sid}, without the "
                                             "device operating", *th1))}
    # (2) with the device operating: Table I training through the guided protocol
    pkg2, scheme2, n2, th2 = s.train(s.record("table1", operate=True), "table1")
    trial = s.run_cues(pkg2.dir, cue_test(alternate_close=False), actuate=True)
    r.exp["2"] = {**trial.score(), "labels": scheme2, "train_frames": n2, "thresholds": th2,
                  "figure": str(trial.figure(out / "exp2.png", f"Subject {sid}, with the "
                                             "device operating", *th2)),
                  "confusion_figure": str(trial.confusion_figure(
                      out / "exp2-confusion.png", f"Subject {sid}, with the device: frames"))}
    # (3), (4) pick and place, arm off the table
    r.exp["3"] = s.pick_and_place(pkg2.dir, figure=out / "exp3-force.png",
                                  title=f"Subject {sid}, pick and place, EMG control")
    r.exp["4"] = s.pick_and_place(None, button=True, figure=out / "exp4-force.png",
                                  title=f"Subject {sid}, pick and place, button control")
    if not robustness:
        return r
    # robustness, all with the classifier from (2), in this order through the session
    test = cue_test(alternate_close=False)
    r.robustness["mid-session"] = s.run_cues(pkg2.dir, test, actuate=True).score()
    fatigue = [(OPEN, 8.0, 0.0), (RELAX, 1.0, 0.0)] * 6  # sustained opening, unscored
    r.robustness["after fatigue"] = s.run_cues(
        pkg2.dir, fatigue + test, actuate=True, unscored_s=54.0).score()
    lifted = [(c, d, 1.0) for c, d, _ in test]
    r.robustness["unseen arm posture"] = s.run_cues(pkg2.dir, lifted, actuate=True).score()
    r.robustness["orthosis-actuated close"] = s.run_cues(
        pkg2.dir, cue_test(alternate_close=True, cycles=9, close_every=True),
        actuate=True).score()
    s.redon(rotation=0.5)
    r.robustness["sensor shift"] = s.run_cues(pkg2.dir, test, actuate=True).score()
    for cond in r.robustness.values():
        cond.pop("event_list", None)
    for e in ("1", "2"):
        r.exp[e].pop("event_list", None)
    return r


def _pct(v) -> str:
    return "n/a" if v is None else f"{v:.1f} %"


def _ratio(text: str) -> float | None:
    a, _, b = str(text).partition("/")
    return int(a) / int(b) if b.strip().isdigit() and a.strip().isdigit() and int(b) else None


def _value(r: SubjectResult, key: str) -> float:
    e = r.exp
    return {"acc1": lambda: e["1"]["accuracy"], "acc2": lambda: e["2"]["accuracy"],
            "ev1": lambda: e["1"]["correct"] / max(1, e["1"]["events"]),
            "ev2": lambda: e["2"]["correct"] / max(1, e["2"]["events"]),
            "pp3": lambda: e["3"]["success"] / max(1, e["3"]["attempts"]),
            "pp4": lambda: e["4"]["success"] / max(1, e["4"]["attempts"])}[key]()


def _spread(runs: list[SubjectResult], key: str) -> str:
    v = np.array([_value(r, key) for r in runs], dtype=float)
    if key.startswith("acc"):
        return f"{v.mean():.1f} % [{v.min():.1f}-{v.max():.1f}]"
    return f"{100 * v.mean():.0f} % [{100 * v.min():.0f}-{100 * v.max():.0f}]"


def differences(results: list[SubjectResult]) -> list[str]:
    """In words: each result more than a little away from the paper's, and what in the
    emulation makes it so."""
    L = ["The emulated subjects are models, not the paper's patients: their EMG statistics "
         "come from healthy forearms in the myo-readings recordings with stroke effects "
         "(weakness, co-contraction, tone from the clinical scores) added; the cued tests "
         "have 18 events for every subject where the paper's had 10 to 18; the plant's "
         "hand is a spring with spastic tone, and pick-and-place success is judged on it.",
         ""]
    for r in results:
        p = PAPER.get(r.subject, {})
        for e, acc_k, ev_k, what in (("1", "acc1", "ev1", "without the device"),
                                      ("2", "acc2", "ev2", "with the device")):
            x = r.exp[e]
            if acc_k in p and abs(x["accuracy"] - p[acc_k]) > 5:
                L.append(f"- {r.subject}, {what}: accuracy {x['accuracy']:.1f} % against the "
                         f"paper's {p[acc_k]} %: "
                         + ("higher: the emulated EMG separates open from close more cleanly "
                            "than this patient's did" if x["accuracy"] > p[acc_k] else
                            "lower: the emulated co-contraction makes the close and relax "
                            "EMG look like opening more often than in this patient")
                         + f" (thresholds L_O {x['thresholds'][0] / 1000:.2f}, L_C "
                         f"{x['thresholds'][1] / 1000:.2f} from cross-validation).")
            pr = _ratio(p.get(ev_k, ""))
            got = x["correct"] / max(1, x["events"])
            if pr is not None and abs(got - pr) > 0.2:
                L.append(f"- {r.subject}, {what}: {x['correct']}/{x['events']} correct events "
                         f"against {p[ev_k]}: the metric asks the command to follow within "
                         "850 ms and then hold; "
                         + ("the emulated subject's effort is steadier than the paper's"
                            if got > pr else "the emulated command is late (the median "
                            "filter's lag on a slow onset) or flickers during sustained "
                            "intent"))
        for e, key, what in (("3", "pp_emg", "EMG"), ("4", "pp_button", "button")):
            x = r.exp[e]
            pr = _ratio(p.get(key, ""))
            got = x["success"] / max(1, x["attempts"])
            if pr is not None and abs(got - pr) > 0.25:
                fails = [f for f in x["reasons"] if f != "ok"]
                why = "; ".join(f"{fails.count(f)}x {f}" for f in sorted(set(fails)))
                L.append(f"- {r.subject}, pick and place with {what}: {x['success']}/"
                         f"{x['attempts']} against the paper's {p[key]}. "
                         + (f"The plant says why: {why}. " if why else "")
                         + (f"The command was OPEN for {100 * x['open_command_share_in_reach']:.0f}"
                            " % of the reach: with the arm lifted the emulated EMG moves away "
                            "from what the classifier was trained on (table posture), which "
                            "the paper's subject A overcame more often than the model does."
                            if what == "EMG" else ""))
    if len(L) == 2:
        L.append("- no result is more than 5 points (accuracy) or 20-25 % (events, tasks) "
                 "from the paper's.")
    return L


def write_report(results: list[SubjectResult], out: Path, seconds: float,
                 spread: list[list[SubjectResult]] | None = None,
                 seeds: tuple[int, ...] = (0,)) -> Path:
    L = ["# The clinic session on the emulated orthosis", "",
         "Emulated subjects A-D (hil/subjects.py: clinical scores from the paper's Table, "
         "EMG statistics calibrated on the real recordings, stroke effects modelled) trained "
         "with the guided protocol through the host link and tested on the emulated "
         f"orthosis. Tables for seed {seeds[0]}; the spread over {len(seeds)} seed(s) below; "
         f"the whole study took {seconds:.0f} s.",
         "", "## Table II: non-functional motions (emulated / paper)", "",
         "| subject | without device: accuracy | correct events | with device: accuracy "
         "| correct events | L_O / L_C (1), (2) |", "|---|---|---|---|---|---|"]
    for r in results:
        p = PAPER.get(r.subject, {})
        e1, e2 = r.exp["1"], r.exp["2"]
        L.append(f"| {r.subject} | {_pct(e1['accuracy'])} / {p.get('acc1', 'n/a')} "
                 f"| {e1['correct']}/{e1['events']} / {p.get('ev1', 'n/a')} "
                 f"| {_pct(e2['accuracy'])} / {p.get('acc2', 'n/a')} "
                 f"| {e2['correct']}/{e2['events']} / {p.get('ev2', 'n/a')} "
                 f"| {e1['thresholds'][0] / 1000:.2f}/{e1['thresholds'][1] / 1000:.2f}, "
                 f"{e2['thresholds'][0] / 1000:.2f}/{e2['thresholds'][1] / 1000:.2f} |")
    L += ["", "## Table III: pick and place, correct tasks (emulated / paper)", "",
          "| subject | EMG control | button control | EMG: open command share while "
          "reaching |", "|---|---|---|---|"]
    for r in results:
        p = PAPER.get(r.subject, {})
        e3, e4 = r.exp["3"], r.exp["4"]
        L.append(f"| {r.subject} | {e3['success']}/{e3['attempts']} / "
                 f"{p.get('pp_emg', 'n/a')} | {e4['success']}/{e4['attempts']} / "
                 f"{p.get('pp_button', 'n/a')} | {100 * e3['open_command_share_in_reach']:.0f} % |")
    L += ["", "## Peak tendon force in pick and place (emulated / paper)", "",
          "| subject | EMG control | button control |", "|---|---|---|"]
    for r in results:
        p = PAPER.get(r.subject, {})
        L.append(f"| {r.subject} | {r.exp['3']['peak_force_n']:.1f} N / "
                 f"{p.get('f_emg', 'n/a')} | {r.exp['4']['peak_force_n']:.1f} N / "
                 f"{p.get('f_button', 'n/a')} |")
    conds = list(results[0].robustness) if results and results[0].robustness else []
    if conds:
        L += ["", "## Robustness (classifier from experiment 2; accuracy, correct events, "
              "spurious changes per minute)", "",
              "| subject | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds)]
        for r in results:
            cells = [f"{_pct(c['accuracy'])}, {c['correct']}/{c['events']}, "
                     f"{c['spurious_per_min']:.1f}/min" for c in r.robustness.values()]
            L.append(f"| {r.subject} | " + " | ".join(cells) + " |")
    L += ["", "## Pick-and-place failures", ""]
    for r in results:
        reasons = [x for x in r.exp["3"]["reasons"] if x != "ok"]
        L.append(f"- {r.subject}, EMG: " + ("; ".join(sorted(set(reasons))) or "none"))
    L += ["", "## Where the emulation differs from the paper, and why", ""]
    L += differences(results)
    if spread:
        L += ["", f"## Seed spread ({len(spread)} seeds: mean, range)", "",
              "Each seed draws a new emulated subject's EMG noise, plant noise and forest; "
              "the tables above are seed " + str(seeds[0]) + ".", "",
              "| subject | accuracy (1) | correct events (1) | accuracy (2) | correct events (2) "
              "| pick and place, EMG | pick and place, button |", "|---|---|---|---|---|---|---|"]
        for sid in [r.subject for r in results]:
            runs = [next(x for x in rs if x.subject == sid) for rs in spread]
            L.append(f"| {sid} | " + " | ".join(_spread(runs, k) for k in (
                "acc1", "ev1", "acc2", "ev2", "pp3", "pp4")) + " |")
    L += ["", "## Figures", "",
          "Experiments 1 and 2: ground truth, command and filtered p_open over the EMG "
          "envelope, every event marked; experiment 2's confusion; pick and place: tendon "
          "force and position against time with the cues (the paper's Fig. 6).", ""]
    for r in results:
        figs = [(f"experiment {e}", r.exp[e].get("figure")) for e in ("1", "2")]
        figs += [("experiment 2, confusion", r.exp["2"].get("confusion_figure")),
                 ("pick and place, EMG", r.exp["3"].get("figure")),
                 ("pick and place, button", r.exp["4"].get("figure"))]
        for what, fig in figs:
            if fig:
                L.append(f"![subject {r.subject}, {what}]({Path(fig).relative_to(out)})")
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("build/study"))
    ap.add_argument("--subjects", default="ABCD")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1,
                    help="seeds seed, seed+1, ...: the report gives their mean and range (the "
                         "robustness conditions run for the first only)")
    ap.add_argument("--quick", action="store_true", help="the four experiments only")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    image = build_image("emu", args.out / "image")
    seeds = tuple(range(args.seed, args.seed + max(1, args.seeds)))
    runs: list[list[SubjectResult]] = []
    for k, seed in enumerate(seeds):
        results = []
        for sid in args.subjects:
            t = time.perf_counter()
            where = args.out / sid if k == 0 else args.out / f"seed{seed}" / sid
            results.append(run_subject(subjects()[sid], where, image, seed=seed,
                                       robustness=not args.quick and k == 0))
            print(f"subject {sid} (seed {seed}) done in {time.perf_counter() - t:.0f} s",
                  file=sys.stderr)
        runs.append(results)
    results = runs[0]
    (args.out / "study.json").write_text(json.dumps(
        [[r.__dict__ for r in rs] for rs in runs], indent=1, default=str))
    rep = write_report(results, args.out, time.perf_counter() - t_start,
                       runs if len(runs) > 1 else None, seeds)
    print(rep.read_text())
    print(f"report: {rep}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
