"""The two scipy C extensions an agent needs, loaded without their packages' `__init__`.

An agent needs scipy for two things only: the assignment solver of the tracker, the prediction
map and the association (`scipy/optimize/_lsap`), and the BLAS table numba checks for when it
sets up its CPU target (`scipy/linalg/cython_blas`, imported by numba's arraymath on the first
kernel it loads, although no kernel here calls BLAS). Both extensions need nothing but numpy, yet
importing them the ordinary way runs `scipy/optimize/__init__.py` (linalg, sparse, special, fft,
spatial and all of optimize: ~40 MB of every agent's resident memory and 1-2 s of its start-up)
and `scipy/linalg/__init__.py` (whose array-API layer imports numpy.f2py, numpy.ma, numpy.testing:
~26 MB) (issue 17, lean agents). So each extension is loaded from its own file: the very objects
the ordinary imports give, so every result is the same. Where scipy's layout differs (another
version), the ordinary import applies.
"""

from __future__ import annotations

import contextlib
import importlib.machinery
import importlib.util
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np


def _extension(subpackage: str, name: str, module_name: str) -> ModuleType | None:
    """scipy/<subpackage>/<name>.<suffix> loaded as `module_name`, or None where it is not there."""
    spec = importlib.util.find_spec("scipy")  # locates the package without importing it
    if spec is None or spec.origin is None:
        return None
    folder = Path(spec.origin).parent / subpackage
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"{name}{suffix}"
        if path.is_file():
            # the module's last name must stay `name`: its init function is PyInit_<name>
            loader = importlib.machinery.ExtensionFileLoader(module_name, str(path))
            module_spec = importlib.util.spec_from_file_location(module_name, str(path), loader=loader)
            if module_spec is None:
                return None
            module = importlib.util.module_from_spec(module_spec)
            loader.exec_module(module)
            return module
    return None


def _load_solver() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    # this package's name keeps it apart from scipy.optimize._lsap, which may be imported as well
    module = _extension("optimize", "_lsap", f"{__name__}._lsap")
    solver: Any = getattr(module, "linear_sum_assignment", None)
    if callable(solver):
        return solver
    from scipy.optimize import linear_sum_assignment as public

    return public


linear_sum_assignment = _load_solver()


@contextlib.contextmanager
def cython_blas_alone() -> Iterator[None]:
    """While inside: scipy.linalg.cython_blas in sys.modules, loaded on its own, for numba to import.

    `import scipy.linalg.cython_blas` then finds it there and runs no scipy.linalg `__init__`. On
    leaving, the entry goes again, so that a later `import scipy.linalg` (or numba compiling a BLAS
    call) imports the package the ordinary way, its submodule attribute included. A no-op where
    scipy.linalg is imported already or the file is not where this scipy keeps it."""
    name = "scipy.linalg.cython_blas"
    module = None
    if name not in sys.modules and "scipy.linalg" not in sys.modules:
        module = _extension("linalg", "cython_blas", name)
    if module is not None:
        sys.modules[name] = module
    try:
        yield
    finally:
        if module is not None and sys.modules.get(name) is module and "scipy.linalg" not in sys.modules:
            del sys.modules[name]
