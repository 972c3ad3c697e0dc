"""Figures (PNG) and the Table II shape."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from host import report as rp

PNG = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG
    return struct.unpack(">II", data[16:24])


def test_trace_figure_is_a_png_with_both_panels(tmp_path: Path) -> None:
    n = 500
    t = np.arange(n) / 50.0
    labels = np.zeros(n, dtype=np.int8)
    labels[100:300] = 1
    labels[300:320] = -1  # unlabelled gap
    cmd = np.roll(np.clip(labels, 0, 1), 12)
    p2 = cmd.astype(int) * 1700 + 150
    emg_t = np.arange(4 * n) / 200.0
    emg = np.random.default_rng(0).integers(-128, 128, (4 * n, 8))
    events = [{"t_s": 2.0, "label": "open", "correct": True},
              {"t_s": 6.0, "label": "close", "correct": False}]
    out = rp.trace_figure(tmp_path / "f.png", t_s=t, labels=labels, command=cmd, p_open2=p2,
                          emg_t=emg_t, emg=emg, events=events, l_open=600, l_close=450,
                          title="t")
    w, h = _png_size(out)
    assert w > 1000 and h > 600
    big_t = np.arange(60_000) / 200.0  # long sessions take the min/max envelope path
    big = np.random.default_rng(1).integers(-128, 128, (60_000, 8))
    out2 = rp.trace_figure(tmp_path / "g.png", t_s=t, labels=labels, command=cmd, p_open2=p2,
                           emg_t=big_t, emg=big)
    assert _png_size(out2) == (w, h)


def test_grid_figure(tmp_path: Path) -> None:
    pts = [{"l_open": a / 100, "l_close": b / 100, "correct": (a + b) % 5, "events": 4,
            "sustained_spurious": int(b < 50)} for a in range(50, 100, 10)
           for b in range(30, 100, 10)]
    out = rp.grid_figure(tmp_path / "grid.png", pts, pts[3])
    assert _png_size(out)[0] > 300
    md = rp.grid_markdown(pts)
    assert md.count("\n") == 2 + 5 and "*" in md


def _ev(subject: str, device: bool, acc: float, n: int, correct: int, events: int) -> dict:
    return {"subject": subject, "with_device": device,
            "metrics": {"accuracy": acc, "n_frames": n, "n_correct": correct,
                        "n_events": events}}


def test_table2_has_the_papers_shape() -> None:
    evs = [_ev("A", False, 0.852, 1000, 11, 18), _ev("A", True, 0.936, 1000, 16, 18),
           _ev("B", False, 0.90, 500, 5, 8), _ev("B", False, 0.80, 1500, 5, 8),
           _ev("D", False, 0.822, 800, 4, 10)]
    md = rp.table2(evs).splitlines()
    assert md[0] == ("| Subject | Without device: % Accuracy | Correct Events "
                     "| With device: % Accuracy | Correct Events |")
    assert md[2] == "| A | 85.2% | 11/18 | 93.6% | 16/18 |"
    assert md[3] == "| B | 82.5% | 10/16 | N/A | N/A |"  # frame-weighted, events summed
    assert md[4] == "| D | 82.2% | 4/10 | N/A | N/A |"
    csv = rp.table2_csv(evs).splitlines()
    assert csv[0].startswith("subject,without_accuracy,without_correct,without_events")
    assert len(csv) == 4


def test_metrics_markdown_lists_every_event() -> None:
    m = {"accuracy": 0.9, "n_frames": 100, "n_unlabelled_frames": 3, "n_correct": 1,
         "n_events": 2, "median_latency_s": 0.3, "spurious_changes_per_min": 1.5,
         "n_spurious_changes": 2, "sustained_spurious_per_min": 0.75,
         "n_sustained_spurious": 1, "confusion": [[50, 5], [5, 40]],
         "events": [{"t_s": 1.0, "label": "open", "correct": True, "latency_s": 0.3,
                     "reason": "ok"},
                    {"t_s": 3.0, "label": "close", "correct": False, "latency_s": None,
                     "reason": "missed"}]}
    md = rp.metrics_markdown(m)
    assert "1/2" in md and "300 ms" in md and "3 unlabelled" in md
    assert "| 3.00 | close | no |  | missed |" in md
