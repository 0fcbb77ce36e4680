"""`linear_sum_assignment` without importing `scipy.optimize`.

The tracker, the prediction map and the association need only scipy's assignment solver (a C
extension, `scipy/optimize/_lsap`, that needs nothing but numpy). Importing it the ordinary way
runs `scipy/optimize/__init__.py`, which imports scipy.linalg, sparse, special, fft, spatial and
the rest of optimize: about 40 MB of every agent's resident memory and a second or two of its
start-up (issue 17, lean agents). So the extension is loaded from its file on its own; it is the
very function `scipy.optimize.linear_sum_assignment` is, so every result is the same. Where
scipy's layout differs (another scipy version), the public import is the fallback.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _load_solver() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    spec = importlib.util.find_spec("scipy")  # locates the package without importing it
    if spec is not None and spec.origin is not None:
        folder = Path(spec.origin).parent / "optimize"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"_lsap{suffix}"
            if path.is_file():
                # the module's last name must stay `_lsap` (its init function is PyInit__lsap);
                # this package's name keeps it apart from scipy.optimize._lsap
                loader = importlib.machinery.ExtensionFileLoader(f"{__name__}._lsap", str(path))
                module_spec = importlib.util.spec_from_file_location(loader.name, str(path), loader=loader)
                if module_spec is None:
                    break
                module = importlib.util.module_from_spec(module_spec)
                loader.exec_module(module)
                solver: Any = getattr(module, "linear_sum_assignment", None)
                if callable(solver):
                    return solver  # type: ignore[no-any-return]
                break
    from scipy.optimize import linear_sum_assignment as public

    return public


linear_sum_assignment = _load_solver()
