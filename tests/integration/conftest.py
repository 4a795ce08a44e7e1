"""Fixtures shared by the multi-process tests."""

from __future__ import annotations

import pytest

from .harness import Launched


@pytest.fixture
def launched(tmp_path):
    """``launched(*args)`` starts ``rd2oc-swarm launch args...``; every launch is closed at the end, and
    the test fails if one left processes that had to be killed."""
    made: list[Launched] = []

    def start(*args: str, env: dict[str, str] | None = None) -> Launched:
        sw = Launched(tmp_path, *args, env=env)
        made.append(sw)
        return sw

    yield start
    for sw in made:
        forced = sw.close()
        assert not forced, f"processes left running (killed): {forced}"
