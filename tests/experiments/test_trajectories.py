"""``experiment trajectories --quick``: Fig. 1 and the animation, on real files."""

import importlib.util

import numpy as np

from .helpers import all_finite, run_quick


def test_quick_run_draws_the_figure_and_animation(tmp_path):
    r, out = run_quick("trajectories", tmp_path)
    assert (out / "trajectories.png").is_file()
    assert not all_finite({k: r[k] for k in ("coverage_progress", "w2", "w2_static", "ticks")})
    assert 0.0 < r["coverage_progress"] <= 1.0
    # The team moved toward its target: closer to it than agents left at their starts.
    assert r["w2"] < r["w2_static"]
    if importlib.util.find_spec("PIL") is not None:
        assert r["animation"] == "trajectories.gif" and (out / "trajectories.gif").is_file()
    else:
        assert r["animation"] is None and "pillow" in r["animation_note"]
    with np.load(out / "trajectory.npz") as data:
        assert data["positions"].shape == (r["ticks"] + 1, r["scenario"]["agents"], 3)


def test_no_animation_option(tmp_path):
    r, out = run_quick("trajectories", tmp_path, "--no-animation")
    assert r["animation"] is None and not (out / "trajectories.gif").exists()
