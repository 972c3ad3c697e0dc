"""Cycles, folds, the threshold grid and its choice, and the profile's forest limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codegen.export import forest_stats
from core import intent, profiles
from hil.emg_source import Replay
from hil.plant import Plant, PlantParams
from hil.rig import Rig
from host import evaluate as ev
from host import labels as lb
from host import session as se
from host import thresholds as th
from host.evaluate import Refused

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MYO = DATA / "myo-readings"
OP, C, U = 1, 0, lb.UNLABELLED


def _labels(spec: str, n: int = 50) -> np.ndarray:
    """'c o c o c' -> runs of n frames; 'u' = unlabelled."""
    code = {"c": C, "o": OP, "u": U}
    return np.concatenate([np.full(n, code[ch], dtype=np.int8) for ch in spec.split()])


def _frames(labels: np.ndarray, p_open: np.ndarray | None = None) -> ev.SessionFrames:
    n = len(labels)
    X = np.zeros((n, 8), dtype=np.int64)
    rng = np.random.default_rng(1)
    base = np.where(labels == OP, 900, 100) if p_open is None else p_open
    X[:, 0] = base + rng.integers(-50, 50, n)
    return ev.SessionFrames(X=X, index=np.arange(n), t_s=np.arange(n) / 50.0, labels=labels,
                            scheme="plain", name="synthetic")


# --------------------------------------------------------------------------- cycles


def test_each_cycle_holds_both_events_and_covers_the_stream() -> None:
    lab = _labels("c o c o c o c")
    b = th.cycle_bounds(lab)
    assert len(b) == 3
    assert b[0][0] == 0 and b[-1][1] == len(lab)
    assert all(b[k][1] == b[k + 1][0] for k in range(len(b) - 1))
    for a, z in b:
        seg = lab[a:z]
        assert seg[0] == C and seg[-1] == C and OP in seg  # close -> open -> close
        assert int(np.sum(np.diff(seg.astype(int)) != 0)) == 2


def test_folds_hold_every_class() -> None:
    """A session as myo-readings gives it: a long rest, then rest/open cycles, then
    rest/fist cycles. Every fold trains on rest, open and close and holds out open and
    close cycles (the first fold used to hold out the whole rest file and the last the
    whole fist file, so one fold trained without any fist)."""
    from host import datasets as ds
    ins = np.concatenate([np.full(300, ds.RELAX)]
                         + [np.r_[np.full(50, ds.RELAX), np.full(50, ds.OPEN)]] * 4
                         + [np.r_[np.full(50, ds.RELAX), np.full(50, ds.CLOSE)]] * 4
                         + [np.full(50, ds.RELAX)]).astype(np.int8)
    labels = np.where(ins == ds.OPEN, OP, C).astype(np.int8)
    cyc = th.cycles(labels, ins)
    assert [c.kind for c in cyc] == ["open"] * 4 + ["close"] * 4
    assert cyc[0].start == 0 and cyc[-1].stop == ins.size
    k, fold_of = th.assign_folds(cyc, 6)
    assert k == 4
    for f in range(k):
        held = [c for c, g in zip(cyc, fold_of, strict=True) if g == f]
        train = np.ones(ins.size, dtype=bool)
        for c in held:
            train[c.start:c.stop] = False
        assert {c.kind for c in held} == {"open", "close"}
        assert set(np.unique(ins[train]).tolist()) == {ds.RELAX, ds.OPEN, ds.CLOSE}
    assert len(th.cycles(labels)) == 4  # without instruction codes: open cycles only


def test_first_trees_are_the_smaller_forest() -> None:
    rng = np.random.default_rng(0)
    X = rng.integers(0, 100, (400, 4))
    y = (X[:, 0] + rng.integers(-20, 20, 400) > 50).astype(int)
    big = th.fit_forest(X, y, th.Limits(12, 6, 10_000), seed=3)
    small = th.fit_forest(X, y, th.Limits(5, 6, 10_000), seed=3)
    np.testing.assert_array_equal(th.first_trees(big, 5).predict_proba(X),
                                  small.predict_proba(X))
    per_tree = th.tree_probabilities(big, X)
    np.testing.assert_allclose(th.prefix_proba(per_tree, 5), small.predict_proba(X),
                               atol=1e-12)


def test_unlabelled_frames_do_not_split_cycles() -> None:
    lab = _labels("c o u o c u c o c")
    assert len(th.cycle_bounds(lab)) == 2
    assert th.cycle_bounds(_labels("c c")) == []
    assert len(th.cycle_bounds(_labels("o c o"))) == 2


def test_single_class_and_too_few_cycles_are_refused_with_the_reason() -> None:
    with pytest.raises(Refused, match="single class: only close"):
        th.check_trainable([_frames(_labels("c c c"))])
    with pytest.raises(Refused, match="single class: only open"):
        th.check_trainable([_frames(_labels("o u o"))])
    with pytest.raises(Refused, match="has 1 open/close cycle; .* needs at least 2"):
        th.check_trainable([_frames(_labels("c o c"))])
    th.check_trainable([_frames(_labels("c o c")), _frames(_labels("c o c"))])  # 2 in all


# ------------------------------------------------------------- firmware thresholds


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 1000), min_size=1, max_size=120),
       st.sampled_from(th.GRID), st.sampled_from(th.GRID), st.integers(1, 30))
def test_grid_commands_equal_the_firmware_intent(p, l_open, l_close, window) -> None:
    """Filter once + Thresholds.decide per pair == core.intent.Intent stepped whole."""
    p = np.asarray(p)
    proba = np.column_stack([1 - p / 1000.0, p / 1000.0])
    ref = ev.run_intent_proba(proba, 1, l_open, l_close, window)
    assert ev.p_open_permille(proba, 1).tolist() == p.tolist()
    p2, full = ev.filtered(p, window)
    assert p2.tolist() == ref.p_open2.tolist()
    assert ev.commands_for(p2, full, l_open, l_close).tolist() == ref.command.tolist()


# --------------------------------------------------------------------------- choice


def _pt(lo, lc, correct, spur, lat, acc=0.9) -> th.GridPoint:
    return th.GridPoint(lo, lc, 4, correct, spur, lat, acc)


def test_choice_no_spurious_first_then_correct_then_latency() -> None:
    pts = [
        _pt(500, 500, 4, 1, 0.20),  # best events and latency, but a spurious change
        _pt(600, 500, 3, 0, 0.30),
        _pt(700, 500, 3, 0, 0.25),  # chosen: no spurious, 3 correct, faster
        _pt(800, 500, 2, 0, 0.10),
    ]
    c = th.choose(pts)
    assert (c.point.l_open, c.point.l_close) == (700, 500)
    assert c.feasible == 3 and "3 of 4 pairs" in c.reason
    tie = th.choose([_pt(600, 500, 3, 0, 0.3, 0.9), _pt(650, 450, 3, 0, 0.3, 0.9)])
    assert tie.point.l_open == 650  # full tie: the more conservative L_O
    acc = th.choose([_pt(600, 500, 3, 0, 0.3, 0.95), _pt(650, 450, 3, 0, 0.3, 0.9)])
    assert acc.point.l_open == 600


def test_choice_falls_back_to_the_fewest_spurious_changes_and_warns() -> None:
    c = th.choose([_pt(500, 500, 4, 3, 0.2), _pt(600, 500, 1, 1, 0.3), _pt(700, 600, 2, 1, 0.4)],
                  margin=0)
    assert (c.point.l_open, c.point.l_close) == (700, 600)
    assert c.feasible == 0 and "no pair avoided" in c.reason and "fallback" in c.reason
    assert c.warning is not None and "may flicker" in c.warning
    assert th.choose([_pt(600, 500, 3, 0, 0.3)]).warning is None


def test_choice_keeps_off_the_edge_of_the_good_region() -> None:
    """With a neighbourhood margin, a pair whose neighbour flickers loses to one whose
    neighbours do not, at equal correct events; with margin 0 latency decides."""
    pts = [_pt(lo, lc, 4, 1 if (lo, lc) == (500, 500) else 0, 0.2 if lo == 550 else 0.3)
           for lo in (500, 550, 600, 650) for lc in (500, 550, 600)]
    edge = th.choose(pts, margin=0)
    assert edge.point.l_open == 550  # the fastest, next to the flickering pair
    inner = th.choose(pts, margin=1)
    assert inner.robust_sustained == 0
    assert (inner.point.l_open, inner.point.l_close) not in {(550, 500), (550, 550),
                                                             (500, 550)}


def test_overrides_pin_the_grid() -> None:
    assert {a for a, _ in th.pairs(l_open=720)} == {720}
    assert {b for _, b in th.pairs(l_close=430)} == {430}
    assert th.pairs(700, 400) == [(700, 400)]
    assert all(a + b >= 1000 for a, b in th.pairs())


def test_cross_validation_avoids_thresholds_that_flicker() -> None:
    """Ambiguous stretches (features seen as often with open as with close labels) inside
    every sustained open and close: thresholds near 0.5 flip the command there. The choice
    must avoid that yet still catch every event, and the grid must show the flicker."""
    spec = " ".join(["c", "o"] * 6 + ["c"])
    lab = _labels(spec, 150)
    rng = np.random.default_rng(3)
    p = np.where(lab == OP, 900, 100) + rng.integers(-60, 60, lab.size)
    for run in range(13):  # 40 ambiguous frames in the middle of every run
        a = run * 150 + 55
        p[a:a + 40] = 500 + rng.integers(-60, 60, 40)
    fr = _frames(lab, p)
    cv = th.cross_validate([fr], th.Limits(5, 6, 500), seed=0, folds=6)
    assert cv.folds == 6 and len(cv.cycles) == 6
    points = th.search(cv, progress=False)
    ch = th.choose(points).point
    assert ch.sustained_spurious == 0
    assert ch.correct == ch.events == 12
    flicker = [q for q in points if q.sustained_spurious > 0]
    assert flicker and all(q.l_open <= 550 or q.l_close <= 550 for q in flicker)
    assert ch.l_open > 500 and ch.l_close > 500


# --------------------------------------------------------------------- forest limits


def test_profiles_carry_forest_limits() -> None:
    for name, prof in profiles.PROFILES.items():
        f = prof["forest"]
        assert set(f) == {"trees", "depth", "nodes"}
        lim = th.Limits.for_profile(name)
        assert lim.trees * (2 * lim.max_leaf_nodes - 1) <= lim.nodes
        assert lim.nodes <= lim.trees * (2 ** (lim.depth + 1) - 1)
    with pytest.raises(Refused, match="unknown board profile"):
        th.Limits.for_profile("esp8266")


@pytest.fixture(scope="module")
def big() -> tuple[np.ndarray, np.ndarray]:
    """Frames of a participant's three sessions: enough to grow every tree to its limit."""
    parts = [ev.session_frames(se.load_any(MYO / f"12345-{k}")) for k in (1, 2, 3)]
    return (np.concatenate([p.X for p in parts]), np.concatenate([p.labels for p in parts]))


@pytest.mark.parametrize("profile", sorted(profiles.PROFILES))
def test_forest_fits_the_profile_limits(big, profile) -> None:
    X, y = big
    lim = th.Limits.for_profile(profile)
    st_ = forest_stats(th.fit_forest(X, y, lim, seed=0))
    assert st_["n_estimators"] == lim.trees
    assert st_["max_depth"] <= lim.depth
    assert st_["n_nodes"] <= lim.nodes
    unlimited = forest_stats(th.fit_forest(X, y, th.Limits(lim.trees, lim.depth, 10 ** 6), 0))
    full = lim.trees * (2 ** (lim.depth + 1) - 1)  # complete trees of that depth
    assert unlimited["n_nodes"] > lim.nodes or lim.nodes >= full  # the limit binds here


@pytest.mark.parametrize("profile", sorted(profiles.PROFILES))
def test_forest_at_the_limits_fits_the_model_budget(big, tmp_path, profile) -> None:
    """codegen measures the package's RAM in the unix port against the profile's model
    budget and refuses more: a forest grown to the limits passes with the backend export
    picks (m2cgen where it fits, the compact forest past it: esp32s3's limits are sized
    for the compact backend)."""
    from codegen.export import export_forest
    from hil import demo
    X, y = big
    model = th.fit_forest(X, y, th.Limits.for_profile(profile), seed=1)
    pkg = export_forest(model, tmp_path / "pkg", model_id="limits", profile=profile,
                        extra_manifest=demo.manifest_extra())
    assert pkg.manifest["budget"]["fits"]


@pytest.mark.parametrize("profile", sorted(profiles.PROFILES))
def test_largest_forest_of_the_profile_loads_on_the_device(big, tmp_path, image, profile):
    """The limits are about the device: a forest grown to them boots in the HIL rig at the
    profile's heap with the model loaded (in the backend export picks for it)."""
    from codegen.export import export_forest
    from hil import demo
    from host.flash import install_emulated
    X, y = big
    model = th.fit_forest(X, y, th.Limits.for_profile(profile), seed=1)
    pkg = export_forest(model, tmp_path / "pkg", model_id="limits", profile=profile,
                        extra_manifest=demo.manifest_extra())
    flash = install_emulated(image, tmp_path / "flash", pkg.dir,
                             dict(demo.device_config(PlantParams(), 20.0), mode="emg"))
    rec = demo.split_session(MYO / "12345-1").test
    res = Rig(flash, Plant(PlantParams(), seed=0), Replay(rec.emg, rec.rate_hz, rec.emg_mode),
              profile=profile).run(demo.BOOT_TO_STREAM_S + 2.0)
    assert not [ln for ln in res.console if "refused" in ln or "MemoryError" in ln], \
        res.console[:20]
    assert any("MODEL" in ln and "loaded" in ln for ln in res.console), res.console[:20]
    assert len(res.telemetry) > 0 and int(intent.Q) == 1000
