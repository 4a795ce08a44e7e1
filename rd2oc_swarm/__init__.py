"""rd2oc-swarm: Riemannian Density-Driven Optimal Control, in process and as a swarm."""

__version__ = "0.1.0"
