"""Loading the project's compiled kernels: plain C built as extension modules, called through ctypes."""

from __future__ import annotations

import ctypes
import importlib.util


def load(module: str, what: str) -> ctypes.CDLL:
    """The shared library of the extension module ``module`` (``what``: what it is, for the error).

    Raises
    ------
    ImportError
        If it was not built, saying how to build it.
    """
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ImportError(
            f"{module} ({what}) is missing: build it with `python setup.py build_ext --inplace` or reinstall the package"
        )
    return ctypes.CDLL(spec.origin)
