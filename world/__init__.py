"""The world process of the distributed swarm: ``python -m world`` (console script ``rd2oc-world``).

The clock, the physics and the radio: see :mod:`world.world` (the process)
and :mod:`world.core` (the tick arithmetic, shared with nothing but the
simulator's own functions). docs/swarm.md describes how to run it.
"""
