"""Build the compiled kernels (plain C, loaded with ctypes): the ellipsoid's geodesics, the inbox check.

Everything else about the distribution lives in pyproject.toml.
"""
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "rd2oc_swarm.manifolds._geodesic",
            sources=["rd2oc_swarm/manifolds/_geodesic.c"],
            extra_compile_args=["-O3", "-std=c99"],
        ),
        Extension(
            "rd2oc_swarm.coverage._inbox_check",
            sources=["rd2oc_swarm/coverage/_inbox_check.c"],
            extra_compile_args=["-O3", "-std=c99"],
        ),
    ]
)
