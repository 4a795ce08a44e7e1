"""``experiment timing --quick``: the timing figures, on real files (no timed assertions)."""

import pytest

from rd2oc_swarm.experiments import timing

from .helpers import all_finite, run_quick


def test_quick_run_reports_every_time(tmp_path):
    r, out = run_quick("timing", tmp_path, "--repeats", "50")
    assert (out / "timing.png").is_file()
    keys = ("riccati_full_matrix_ms", "riccati_fast_ms", "step_ms", "ratio_to_paper", "share_of_dt", "horizon_sweep")
    assert not all_finite({k: r[k] for k in keys})
    for k in keys[:3]:
        assert r[k] > 0
    assert r["paper_riccati_ms"] == timing.PAPER_RICCATI_MS and r["dt_ms"] == pytest.approx(100.0)
    assert r["ratio_to_paper"]["step"] == pytest.approx(r["step_ms"] / timing.PAPER_RICCATI_MS)
    assert len(r["horizon_sweep"]["T"]) == len(r["horizon_sweep"]["fast_us"])
    assert r["repeats"] == 50 and r["rounds"] == 1
