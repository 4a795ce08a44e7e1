"""``experiment ablation --quick``: three methods, on real files."""

import numpy as np

from rd2oc_swarm.experiments import ablation
from rd2oc_swarm.manifolds import Ellipsoid

from .helpers import all_finite, run_quick


def test_quick_run_compares_the_three_methods(tmp_path):
    r, out = run_quick("ablation", tmp_path)
    assert (out / "ablation.png").is_file()
    assert r["variants"] == list(ablation.VARIANTS)
    for v in ablation.VARIANTS:
        w, c = r["w2"][v], r["coverage"][v]
        assert not all_finite(w) and not all_finite(c)
        assert len(w["mean"]) == len(r["checkpoints"]) and len(c["mean"]) == r["ticks"] + 1
        assert np.all(np.diff(c["mean"]) >= -1e-12)  # coverage never decreases
        assert 0.0 <= c["mean"][-1] <= 1.0 and np.all(np.array(w["mean"]) > 0)
        assert np.all(np.array(w["min"]) <= np.array(w["max"]))
        t = r["table"][v]
        assert t["w2_final_mean"] == w["mean"][-1]
    # Without sharing, agents consume the same samples: less of the target is covered.
    assert r["coverage"]["no_stage_c"]["mean"][-1] < r["coverage"]["rd2oc"]["mean"][-1]


def test_projected_move_stays_on_the_surface():
    m = Ellipsoid(3.0, 2.0, 1.5)
    rng = np.random.default_rng(0)
    x = m.random_uniform(5, rng)
    v = m.to_tangent(x, rng.standard_normal((5, 3)))
    u = rng.standard_normal((5, 3))  # ambient, not tangent
    x1, v1 = ablation.projected_move(m, x, v, u, 0.1)
    assert np.all(m.contains(x1))
    normals = m.to_tangent(x1, v1) - v1
    np.testing.assert_allclose(normals, 0.0, atol=1e-12)
