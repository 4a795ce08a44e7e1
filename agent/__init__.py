"""One agent of the distributed swarm per process: ``python -m agent`` (console script ``rd2oc-agent``).

Thin: a zenoh session around :class:`rd2oc_swarm.control.controller.AgentController`
(Stages A and B, and Stage C through the deltas the world relays). It imports
neither scipy, matplotlib nor POT. See :mod:`agent.agent`.
"""
