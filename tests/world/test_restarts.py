"""An agent started again under its id, in a whole lockstep run (the world's core and real agent cores).

It begins from its own row as the world's mirror holds it (the setup reply's
``row``): it never reuses a version, never consumes its own past again, and
the team's coverage is what every incarnation consumed.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.scenario import parse_scenario

from .helpers import drive, small


def _scenario(comm_range: float | None, seed: int):
    raw = small("paper", agents=4, samples=60, steps=40, seed=seed).source
    if comm_range is not None:
        raw["comm"] = {"range": comm_range}
    return parse_scenario(raw)


@pytest.mark.parametrize("comm_range", [0.0, None], ids=["range 0", "default range"])
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16), plan=st.lists(st.tuples(st.integers(1, 39), st.integers(0, 3)), max_size=4))
def test_a_restarted_agent_goes_on_from_its_past(comm_range, seed, plan):
    sc = _scenario(comm_range, seed)
    restarts: dict[int, set[int]] = {}
    for k, i in plan:
        restarts.setdefault(k, set()).add(i)
    retired: dict = {}
    core, results, agents = drive(sc, restart=lambda k: sorted(restarts.get(k, ())), retired=retired)
    beta0 = core.beta0
    truth = np.zeros((sc.agents, beta0.shape[0]))  # what each agent consumed, summed over its incarnations
    for i, a in agents.items():
        cores = [*retired.get(i, []), a]
        start = np.zeros_like(beta0)
        top = 0
        for c in cores:
            led = c.controller.ledger
            row = led.consumed(i)
            assert (row >= start).all()  # each incarnation began from the previous one's row ...
            truth[i] += row - start
            stamps = led.stamps(i)
            new = stamps > top
            assert (stamps[~new] <= top).all() and (new.sum() == 0 or stamps[new].min() > top)  # ... and its versions
            top = max(top, int(stamps.max(initial=0)))
            start = row
        np.testing.assert_allclose(core.bodies[i].consumed, truth[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.controller.ledger.consumed(i), truth[i], rtol=0, atol=1e-12)
        if comm_range == 0.0:
            # it knows only its own row: it took no mass it had taken before
            assert (truth[i] <= beta0 + 1e-12).all()
            np.testing.assert_allclose(a.controller.belief, np.maximum(beta0 - truth[i], 0.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(core.team_belief, np.maximum(beta0 - truth.sum(axis=0), 0.0), rtol=0, atol=1e-12)
    assert results[-1].coverage == pytest.approx(1.0 - core.team_belief.sum() / beta0.sum(), abs=1e-12)
