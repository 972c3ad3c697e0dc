"""Red-team review of issues 12, 13 and 15 (REVIEW_12_13_15.md): each test shows one
defect and fails on the code as reviewed (d959b85). Run one at a time:

    .venv/bin/python -m pytest tests/test_review_12_13_15.py -k NAME

The tests of the findings fixed since live beside the code they test:
R1, R2 tests/test_esp32_profile.py (test_make_run_fails_when_...), R5, R6 and the radio's
read BURST tests/test_conformance.py, R7, R9, R11 (a-c) tests/test_cli_errors.py, R8, R10
tests/test_packaging.py, R11 (d) tests/test_clinic_browser.py. R3 and R4 (the bench
goals, fixed on main in d9598a6, with tests/test_export_alloc.py) stay here as written.
"""

from __future__ import annotations

import pytest

# ------------------------------------------------------- issue 12: the bench goals


@pytest.fixture(scope="module")
def backend_rows(tmp_path_factory):
    from codegen import bench

    r = bench.run("12345-1", [10, 30], 8, tmp_path_factory.mktemp("cbench"))
    out = {}
    for f in r["forests"]:
        for row in f["rows"]:
            if row.get("bits") == 32:
                out[(f["trees"], row["backend"])] = row
    return out


def test_R3_compact_is_40x_m2cgen_on_30_trees(backend_rows):
    """Issue 12's goal: compact at least 40x faster than m2cgen's .mpy on 30 trees of
    depth 8 (ratio in one process, at the profile's heap). make bench prints 28.2x."""
    m2 = backend_rows[(30, "m2cgen .mpy")]["us"]
    viper = backend_rows[(30, "compact viper")]["us"]
    assert m2 / viper >= 40, f"compact viper {viper:.2f} us, m2cgen {m2:.2f} us: {m2 / viper:.1f}x"


def test_R4_the_backend_shipped_by_default_allocates_nothing_per_frame(tmp_path, split,
                                                                      backend_rows):
    """Issue 12: "no allocation on the per-frame path including the classifier". The
    export ships m2cgen wherever it fits (the 10-tree forest of make flash/demo/train on
    the esp32s3), and m2cgen's p_open allocates ~2.2 KB per frame on the 32-bit build, so
    collections still fall inside control steps on the default configuration. The
    heap-locked tests (tests/mp/alloc_cases.py) use the compact forest only."""
    from codegen.export import export_forest
    from host import train

    model = train.train_forest(split.train, n_estimators=10, max_depth=8, seed=0)
    pkg = export_forest(model, tmp_path / "pkg", profile="esp32s3", model_id="review-r4",
                        extra_manifest={"features": {"emg_mode": 0x03, "rate_hz": 50,
                                                     "channels": list(range(8)),
                                                     "envelope_window": 40}})
    shipped = {"m2cgen": "m2cgen .mpy", "compact": "compact viper"}[pkg.backend]
    alloc = backend_rows[(10, shipped)]["alloc_b"]
    assert alloc == 0, f"esp32s3 ships {pkg.backend}; its classifier allocates {alloc} B/frame"
