"""A hook for tests: the world drops a share of the states it sends and the controls it receives.

Set ``RD2OC_WORLD_DROP`` to a fraction in ``[0, 1)`` (and optionally
``RD2OC_WORLD_DROP_SEED`` to an integer) in the world's environment; the
launcher passes its environment on. The final tick's messages are never
dropped (see docs/sharing.md). The world counts what it dropped in
``metrics.json`` (``dropped_messages``). Nothing else in the product uses it.
"""

from __future__ import annotations

import random
from collections.abc import Mapping

from rd2oc_swarm.errors import ConfigError

DROP_ENV = "RD2OC_WORLD_DROP"
SEED_ENV = "RD2OC_WORLD_DROP_SEED"


class Drops:
    """Drop each message with probability ``fraction``, from a generator seeded with ``seed``.

    Parameters
    ----------
    fraction : float
        In ``[0, 1)``.
    seed : int
    """

    def __init__(self, fraction: float, seed: int = 0) -> None:
        if not 0.0 <= fraction < 1.0:
            raise ConfigError(f"{DROP_ENV}: expected a fraction in [0, 1), got {fraction!r}")
        self.fraction = fraction
        self._rng = random.Random(seed)
        self.dropped = 0

    @staticmethod
    def from_env(environ: Mapping[str, str]) -> Drops | None:
        """The hook the environment asks for (None: no ``RD2OC_WORLD_DROP``).

        Raises
        ------
        ConfigError
            If a variable does not parse or is out of range.
        """
        text = environ.get(DROP_ENV)
        if text is None:
            return None
        try:
            fraction = float(text)
        except ValueError:
            raise ConfigError(f"{DROP_ENV}: expected a fraction in [0, 1), got {text!r}") from None
        seed_text = environ.get(SEED_ENV, "0")
        try:
            seed = int(seed_text)
        except ValueError:
            raise ConfigError(f"{SEED_ENV}: expected an integer, got {seed_text!r}") from None
        return Drops(fraction, seed)

    def drop(self) -> bool:
        """Whether to drop the next message (counted)."""
        if self._rng.random() < self.fraction:
            self.dropped += 1
            return True
        return False
