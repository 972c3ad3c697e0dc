"""The study's table-building code (hil/study.py: write_report, differences and their
helpers) on hand-made results, each cell a known answer worked out from the definitions:
no emulator run, so every number in the tables is one written here."""

from __future__ import annotations

from hil import study
from hil.study import SubjectResult


def _exp(acc, correct, events, th=(1500, 2500)):
    return {"accuracy": acc, "correct": correct, "events": events, "thresholds": list(th)}


def _pp(success, attempts, reasons, share=0.25, force=50.0, figure=None):
    d = {"success": success, "attempts": attempts, "reasons": reasons,
         "open_command_share_in_reach": share, "peak_force_n": force}
    if figure:
        d["figure"] = figure
    return d


def _a(tmp=None):
    """Subject A against the paper (acc1 85.2, ev1 11/18, acc2 93.6, ev2 16/18, pick and
    place 6/13 EMG, 3/3 button, 59.6 N EMG, 53.7 N button)."""
    return SubjectResult("A", exp={
        "1": _exp(85.0, 11, 18, (1250, 2750)),  # 0.2 points and 0/18 off: no remark
        "2": _exp(80.0, 10, 18),  # 13.6 points lower; 10/18 against 16/18: 0.33 lower
        "3": _pp(3, 3, ["ok", "ok", "ok"], share=0.5, force=61.25,
                 figure=str(tmp / "A" / "pp3.png") if tmp else None),
        "4": _pp(3, 3, ["ok"] * 3, force=52.0)})


def _d():
    """Subject D: the paper has experiment 1 only (acc1 82.2, ev1 4/10)."""
    return SubjectResult("D", exp={
        "1": _exp(90.0, 9, 10),  # 7.8 points higher; 0.9 against 0.4: both remarked
        "2": _exp(70.0, 2, 10),
        "3": _pp(1, 4, ["ok", "dropped", "hand not open", "dropped"], force=40.0),
        "4": _pp(4, 4, ["ok"] * 4, force=45.5)})


def test_pct_and_ratio():
    assert study._pct(None) == "n/a"
    assert study._pct(85.04) == "85.0 %" and study._pct(100) == "100.0 %"
    assert study._ratio("6/13") == 6 / 13 and study._ratio(" 3 / 4 ") == 0.75
    for text in ("", "3", "x/3", "3/x", "3/0", None):
        assert study._ratio(text) is None, text


def test_value_and_spread_over_seeds():
    a, d = _a(), _d()
    assert study._value(a, "acc1") == 85.0 and study._value(a, "acc2") == 80.0
    assert study._value(a, "ev1") == 11 / 18 and study._value(d, "ev2") == 0.2
    assert study._value(a, "pp3") == 1.0 and study._value(d, "pp3") == 0.25
    no_attempts = SubjectResult("X", exp={"3": _pp(0, 0, []), "4": _pp(0, 0, [])})
    assert study._value(no_attempts, "pp3") == 0.0  # max(1, 0): no division by zero
    # accuracies are percent already: mean and range to 0.1; ratios to whole percent
    assert study._spread([a, d], "acc1") == "87.5 % [85.0-90.0]"
    assert study._spread([a, d], "acc2") == "75.0 % [70.0-80.0]"
    assert study._spread([a, d], "pp3") == "62 % [25-100]"  # mean 0.625, :.0f rounds to even
    assert study._spread([a, d], "pp4") == "100 % [100-100]"
    assert study._spread([a], "ev1") == "61 % [61-61]"  # 11/18 = 61.1 %


def test_differences_name_each_result_off_the_papers_and_only_those():
    lines = study.differences([_a(), _d()])
    head, body = lines[:2], lines[2:]
    assert head[0].startswith("The emulated subjects are models") and head[1] == ""
    assert len(body) == 5, body
    a2, a_ev2, a_pp, d1, d_ev1 = body
    assert a2.startswith("- A, with the device: accuracy 80.0 % against the paper's 93.6 %: "
                         "lower:") and "(thresholds L_O 1.50, L_C 2.50" in a2
    assert a_ev2.startswith("- A, with the device: 10/18 correct events against 16/18:")
    assert "late" in a_ev2
    assert a_pp.startswith("- A, pick and place with EMG: 3/3 against the paper's 6/13. ")
    assert "The plant says why" not in a_pp  # every attempt ok: no failure to name
    assert "OPEN for 50 %" in a_pp
    assert d1.startswith("- D, without the device: accuracy 90.0 % against the paper's "
                         "82.2 %: higher:")
    assert d_ev1.startswith("- D, without the device: 9/10 correct events against 4/10")
    assert "steadier" in d_ev1
    # no paper value for D's experiment 2 or pick and place: nothing said about them


def test_differences_within_the_margins_say_so():
    a = _a()
    a.exp["2"] = _exp(89.0, 16, 18)  # 4.6 points and 0/18 off: within the margins
    a.exp["3"] = _pp(9, 13, ["ok"] * 9 + ["dropped"] * 4)  # 9/13 vs 6/13: 0.23 off
    lines = study.differences([a])
    assert lines[2:] == ["- no result is more than 5 points (accuracy) or 20-25 % (events, "
                         "tasks) from the paper's."]


def test_pick_and_place_failures_are_counted_by_reason():
    d = _d()
    d.exp["3"] = _pp(1, 4, ["ok", "dropped", "hand not open", "dropped"])
    study.PAPER["D"]["pp_emg"] = "4/4"  # a paper value to differ from, for this case only
    try:
        lines = study.differences([d])
    finally:
        del study.PAPER["D"]["pp_emg"]
    pp = [x for x in lines if "pick and place with EMG" in x]
    assert len(pp) == 1
    assert "1/4 against the paper's 4/4. The plant says why: 2x dropped; 1x hand not open. " \
        in pp[0]


def test_write_report_tables(tmp_path):
    (tmp_path / "A").mkdir()
    a, d = _a(tmp_path), _d()
    a.robustness = {"electrode shift": {"accuracy": 70.0, "correct": 12, "events": 18,
                                         "spurious_per_min": 1.25}}
    d.robustness = {"electrode shift": {"accuracy": None, "correct": 0, "events": 18,
                                         "spurious_per_min": 0.0}}
    path = study.write_report([a, d], tmp_path, 123.4, spread=[[a, d], [_a(), _d()]],
                              seeds=(7, 8))
    assert path == tmp_path / "report.md"
    text = path.read_text()
    lines = text.splitlines()
    assert "Tables for seed 7; the spread over 2 seed(s) below; the whole study took 123 s." \
        in lines[2]
    assert ("| A | 85.0 % / 85.2 | 11/18 / 11/18 | 80.0 % / 93.6 | 10/18 / 16/18 "
            "| 1.25/2.75, 1.50/2.50 |") in lines
    assert ("| D | 90.0 % / 82.2 | 9/10 / 4/10 | 70.0 % / n/a | 2/10 / n/a "
            "| 1.50/2.50, 1.50/2.50 |") in lines
    assert "| A | 3/3 / 6/13 | 3/3 / 3/3 | 50 % |" in lines
    assert "| D | 1/4 / n/a | 4/4 / n/a | 25 % |" in lines
    assert "| A | 61.2 N / 59.6 | 52.0 N / 53.7 |" in lines  # 61.25 to even: 61.2
    assert "| D | 40.0 N / n/a | 45.5 N / n/a |" in lines
    assert "| subject | electrode shift |" in lines
    assert "| A | 70.0 %, 12/18, 1.2/min |" in lines  # 1.25 to even: 1.2
    assert "| D | n/a, 0/18, 0.0/min |" in lines
    assert "- A, EMG: none" in lines
    assert "- D, EMG: dropped; hand not open" in lines
    # the spread: the same results twice, so each mean is the value and the range a point
    assert "## Seed spread (2 seeds: mean, range)" in lines
    assert ("| A | 85.0 % [85.0-85.0] | 61 % [61-61] | 80.0 % [80.0-80.0] | 56 % [56-56] "
            "| 100 % [100-100] | 100 % [100-100] |") in lines
    assert "![subject A, pick and place, EMG](A/pp3.png)" in lines
    assert sum(x.startswith("![") for x in lines) == 1  # only the figure that exists
    # the differences section is differences()' lines, in order
    i = lines.index("## Where the emulation differs from the paper, and why")
    assert lines[i + 2:i + 2 + 7] == study.differences([a, d])


def test_write_report_without_robustness_or_spread(tmp_path):
    path = study.write_report([_d()], tmp_path, 5.0)
    text = path.read_text()
    assert "## Robustness" not in text and "## Seed spread" not in text
    assert "the spread over 1 seed(s) below" in text and "Tables for seed 0;" in text
