"""Loading the compiled kernels."""

from __future__ import annotations

import pytest

from rd2oc_swarm import _clib


def test_a_kernel_that_was_not_built_is_named_with_how_to_build_it():
    with pytest.raises(ImportError, match=r"rd2oc_swarm\.no_such_kernel \(a test kernel\) is missing: build it with"):
        _clib.load("rd2oc_swarm.no_such_kernel", "a test kernel")


def test_the_built_kernels_load_with_their_functions():
    assert hasattr(_clib.load("rd2oc_swarm.manifolds._geodesic", "geodesics"), "rd2oc_geo_log")
