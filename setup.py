"""Build the compiled kernel (plain C, loaded with ctypes): the ellipsoid's geodesics.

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
    ]
)
