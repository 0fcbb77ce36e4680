"""A numba cache locator that keys a kernel's cache by its path inside the package, not on disk.

numba's own locators put a function's cache under a sha1 of its source file's absolute directory,
so a cache compiled from one copy of the sources (the wheel's build tree) never matches another
copy (site-packages), although everything else numba checks is path-free in numba 0.68.1: the
source stamp is a hash of the file's content, the index key the signature, the CPU and the
bytecode. This locator places the cache of a file inside the vehicle_agent package at
`<NUMBA_CACHE_DIR>/vehicle_agent/<subpackage path>`, so two copies with the same content share one
cache: that is what lets the wheel ship its compiled kernels (see `vehicle_agent.compiled`).

numba imports this module itself (NUMBA_CACHE_LOCATOR_CLASSES, set in `vehicle_agent/__init__.py`)
when it caches the first function, numba being loaded by then; for a file outside the package it
returns None, and numba's default locators, listed after it, handle that file.
"""

from __future__ import annotations

import os
from typing import Any

from numba.core import config
from numba.core.caching import _CacheLocator, _SourceFileBackedLocatorMixin

PACKAGE_NAME = "vehicle_agent"


def package_subpath(py_file: str) -> str | None:
    """The directory of py_file relative to the directory holding its top-level package
    (`vehicle_agent/codec` for `.../vehicle_agent/codec/planes.py`), or None when that top-level
    package is not vehicle_agent."""
    directory = os.path.dirname(os.path.abspath(py_file))
    top = None
    probe = directory
    # the top-level package is the last directory, walking up, that still has an __init__.py
    while os.path.isfile(os.path.join(probe, "__init__.py")):
        top = probe
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if top is None or os.path.basename(top) != PACKAGE_NAME:
        return None
    return os.path.relpath(directory, os.path.dirname(top))


def _cache_root() -> str:
    """NUMBA_CACHE_DIR as numba read it ("" when unset)."""
    return str(config.CACHE_DIR)  # type: ignore[attr-defined]  # numba sets its config attributes at run time


class PackageCacheLocator(_SourceFileBackedLocatorMixin, _CacheLocator):
    """numba cache locator: `<NUMBA_CACHE_DIR>/<package_subpath(file)>` for the package's files."""

    def __init__(self, py_func: Any, py_file: str, subpath: str) -> None:
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._cache_path = os.path.join(_cache_root(), subpath)

    def get_cache_path(self) -> str:
        return self._cache_path

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> PackageCacheLocator | None:
        subpath = package_subpath(py_file) if os.path.exists(py_file) else None
        if not _cache_root() or subpath is None:
            return None
        locator = cls(py_func, py_file, subpath)
        try:
            locator.ensure_cache_path()
        except OSError:  # not writable: numba's next locator decides
            return None
        return locator
