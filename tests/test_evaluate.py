"""Offline evaluation runs the firmware's own intent code: it gives the commands a HIL run
of the same stream gives, frame for frame; and its scoring follows DESIGN.md."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from codegen.export import export_forest
from hil import demo
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import datasets as ds
from host import donning as dn
from host import evaluate as ev
from host import metrics
from host import session as se
from host import thresholds as th
from host.cli import manifest_extra
from host.datasets import slice_time
from host.firmware import use_firmware

use_firmware()
from core import donning as core_donning  # noqa: E402
from core import featspec  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MYO = DATA / "myo-readings"


TD = featspec.spec(featspec.TD, 24, 2, 8)


@pytest.fixture(scope="module")
def trained(split) -> th.Trained:
    """The workbench's own training on a synthetic protocol session (Table I labels), on
    the time-domain features, a forest both backends fit."""
    s = se.protocol_session(MYO / "12345-1", repeats=2)
    tr = th.train([ev.session_frames(s, spec=TD)], th.Limits(10, 8, 800), seed=0,
                  l_open=700, l_close=450, progress=False)
    tr.reference = dn.means([s])
    return tr


@pytest.mark.parametrize(("backend", "donning"), [("m2cgen", None), ("compact", None),
                                                  ("compact", (3, [256, 280, 256, 240, 256,
                                                                   256, 300, 256]))])
def test_offline_commands_equal_hil_frame_for_frame(trained, split, image, tmp_path,
                                                   backend, donning) -> None:
    """The package `orthosis train` writes, flashed on the emulated board and fed a
    recorded stream over the emulated Myo link: the firmware's telemetry (command, p_open,
    2 x filtered p_open, features) equals the offline evaluation of the same session,
    every frame; with a donning map in config.json too (applied before the features)."""
    from host.flash import install_emulated
    pkg = export_forest(trained.model, tmp_path / "pkg", model_id="eq", backend=backend,
                        extra_manifest=manifest_extra(ds.EMG_MODE_RAW, trained.l_open,
                                                      trained.l_close, {}, spec=TD,
                                                      reference=trained.reference))
    t0 = float(split.test.t_s[0])
    rec = slice_time(split.test, t0, t0 + 24.0)
    if len(rec) % 2:  # raw notifications carry sample pairs
        rec = slice_time(rec, t0, float(rec.t_s[-1]))
    cfg = dict(demo.device_config(PlantParams(), 20.0), mode="emg")
    cmap = None
    if donning is not None:  # the band went on 3 electrodes round; its map undoes that
        cmap = core_donning.ChannelMap(*donning)
        cfg.update(cmap.as_config(), donning_model="eq")
        rec = dataclasses.replace(rec, emg=np.roll(rec.emg, donning[0], axis=1))
    flash = install_emulated(image, tmp_path / "flash", pkg.dir, cfg)
    rig = Rig(flash, Plant(PlantParams(), seed=4), Replay(rec.emg, rec.rate_hz, rec.emg_mode))
    res = rig.run(demo.BOOT_TO_STREAM_S + rec.duration_s + 0.5)
    tel = res.telemetry
    assert any(f"L_O={trained.l_open} L_C={trained.l_close}" in ln for ln in res.console)
    if donning is not None:
        assert any("DONNING shift 3" in ln for ln in res.console), res.console[:20]

    e = ev.evaluate(ev.load_package(pkg.dir), se.from_recording(rec, {"subject": "12345"}),
                    cmap=cmap)
    assert (e.l_open, e.l_close) == (700, 450)
    assert e.frames.X.shape[1] == 32
    assert len(tel) == len(e.run.command) > 1000  # every frame, none lost or added
    assert tel["frame"].astype(int).tolist() == list(range(1, len(tel) + 1))
    assert tel["command"].astype(int).tolist() == e.run.command.tolist()
    assert tel["p_open"].astype(int).tolist() == e.run.p_open.tolist()
    assert tel["p_open2"].astype(int).tolist() == e.run.p_open2.tolist()
    if "e0" in tel.dtype.names:  # the device's feature vectors (telemetry: the MAV block)
        dev_X = np.column_stack([tel[f"e{i}"] for i in range(8)]).astype(np.int64)
        assert dev_X.tolist() == e.frames.X[:, :8].tolist()
    assert int(np.sum(np.diff(e.run.command) != 0)) >= 4  # the stream really moves it
    # and the HIL commands scored on the session's labels give the same metrics
    hil = ev.score(tel["command"].astype(np.int8), e.frames.labels, e.frames.t_s)
    assert hil == e.metrics


def test_offline_run_uses_the_firmware_intent(trained) -> None:
    """run_intent == stepping core.intent.Intent by hand with the package's score."""
    from core import intent
    s = se.protocol_session(MYO / "45612-2", repeats=1)
    fr = ev.session_frames(s, spec=TD)
    score = lambda x: trained.model.predict_proba(np.asarray([x]))[0].tolist()  # noqa: E731
    run = ev.run_intent(score, trained.open_index, fr.X[:300], 650, 550)
    it = intent.Intent(intent.Classifier(score, trained.open_index), ev.WINDOW, 650, 550)
    assert run.command.tolist() == [it.step(list(r)) for r in fr.X[:300].tolist()]
    assert demo.offline_commands(score, trained.open_index, fr.X[:300], ev.WINDOW, 650,
                                 550).tolist() == run.command.tolist()


def test_sustained_spurious_counts_only_departures_during_sustained_intent() -> None:
    t = np.arange(200) / 50.0
    gt = np.zeros(200, dtype=np.int8)
    gt[50:150] = 1  # open from 1.0 s to 3.0 s
    cmd = gt.copy()
    cmd[:60] = 0  # late switch (0.2 s): not spurious
    cmd[100:110] = 0  # drops out 1 s into sustained open: one departure
    cmd[152:156] = 1  # stays open 0.04 s after the close: not sustained yet
    sus = metrics.sustained_spurious(cmd, gt, t)
    assert sus.tolist() == [100]
    cmd2 = cmd.copy()
    cmd2[190:] = 1  # 0.8 s after the close: not counted; at 0.86 s it would be
    assert metrics.sustained_spurious(cmd2, gt, t).tolist() == [100]
    cmd2[193:] = 1
    cmd2[190:193] = 0
    assert metrics.sustained_spurious(cmd2, gt, t).tolist() == [100, 193]


def test_score_reports_the_paper_and_field_metrics() -> None:
    t = np.arange(500) / 50.0
    gt = np.zeros(500, dtype=np.int8)
    gt[100:250] = 1
    cmd = np.roll(gt, 15)  # 300 ms late everywhere
    s = ev.score(cmd, gt, t)
    assert s["n_events"] == 2 and s["n_correct"] == 2
    assert [e["latency_s"] for e in s["events"]] == pytest.approx([0.3, 0.3])
    assert s["accuracy"] == pytest.approx(1 - 30 / 500)
    assert s["confusion"] == metrics.confusion(cmd, gt).tolist()
    assert s["spurious_changes_per_min"] == 0 and s["n_sustained_spurious"] == 0


def test_evaluate_refuses_an_emg_mode_mismatch(tmp_path) -> None:
    rng = np.random.default_rng(0)
    X = rng.integers(0, 1000, (200, 8))
    y = (X[:, 0] > 500).astype(int)
    model = th.fit_forest(X, y, th.Limits(2, 3, 14), 0)
    pkg = export_forest(model, tmp_path / "p", model_id="m",
                        extra_manifest=manifest_extra(ds.EMG_MODE_ENVELOPE, 600, 600, {}))
    s = se.load_any(MYO / "12345-1" / "2.txt")  # raw mode 0x03
    with pytest.raises(ev.Refused, match="model expects EMG mode 0x01"):
        ev.evaluate(ev.load_package(pkg.dir), s)
