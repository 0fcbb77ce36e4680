"""The project's compiled (numba) kernels: where their machine code is cached, one warm-up for
all of them, and the lock that keeps a fleet of processes from compiling them at once.

Cache. numba caches a function's machine code keyed by that function's own source file, so an
edit of a kernel it calls in another module would leave stale code. The cache directory is
therefore keyed by a digest of every kernel module's source (and of the modules they import from
this package, whose constants numba freezes into the code), the numba, numpy and scipy versions and
the Python version: any change compiles anew (once, about a minute of one core), nothing stale is
ever loaded. Inside it a kernel's cache lies at its path in the package (`numba_locator`), not at
a hash of its absolute path as numba's own locators put it, so a cache compiled from one copy of
the sources is valid for every copy with the same content.

Shipped cache. A wheel build compiles every step and ships the cache in the wheel, under
`_kernel_cache/<digest>` (build_backend/kernel_cache_build.py); `install_shipped_cache` copies it
into the user cache directory the first time the package is imported, before anything imports
numba, so the first run loads the kernels instead of compiling them. numba still checks every
entry (the CPU is part of its index key): on another machine, or against other numpy / scipy
versions (another digest), the kernels are compiled once as without a shipped cache.

Warm-up. Each kernel module registers a step (`warm_up_step`) that calls its kernels with the
argument types of a real run; `warm_up(steps)` loads them (from the cache in well under a second,
or by compiling) under an exclusive file lock (one per cache directory), so processes started
together compile one after the other and the later ones load what the first cached. The launcher
warms up every step before it starts the fleet and marks them loaded in its children's environment
(`mark_loaded_for_children`): its agents, knowing the kernels are on disk, load them under a shared
lock, side by side. An agent warms up in the background from the moment it is built, and declares
itself ready only once its kernels are loaded (a realtime fleet's clock never starts on a vehicle
whose first cycle would wait for them).

This module must not import numba at module level: `vehicle_agent/__init__.py` imports it to set
NUMBA_CACHE_DIR and NUMBA_CACHE_LOCATOR_CLASSES before anything imports numba.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import re
import shutil
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator
from importlib import metadata
from pathlib import Path

import numpy as np

PACKAGE_ROOT = Path(__file__).resolve().parent
# step name -> the module that registers it (imported on demand by `warm_up`)
STEP_MODULES = {
    "codec": "vehicle_agent.codec.planes",
    "collaboration": "vehicle_agent.collaboration.layer",
    "gp-fusion": "vehicle_agent.collaboration.fusion.gp_fuser",
}
ALL_STEPS = tuple(STEP_MODULES)
# the compiled kernels a wheel ships, one directory per source digest (see build_backend/)
SHIPPED_CACHE = PACKAGE_ROOT / "_kernel_cache"
# numba tries these in order: ours for the package's files, then numba's defaults for any other
CACHE_LOCATORS = ",".join(
    ["vehicle_agent.numba_locator.PackageCacheLocator", "UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator"]
    + ["IPythonCacheLocator", "ZipCacheLocator"]
)
# numba's compiled code depends on these packages' versions beside its own
_VERSIONED = ("numba", "numpy", "scipy")

# {"cache": NUMBA_CACHE_DIR, "steps": [...]}: the steps the parent process loaded from that cache
LOADED_ENV = "COLLAB_KERNELS_LOADED"

_STEPS: dict[str, Callable[[], None]] = {}
_DONE: set[str] = set()
_THREADS: dict[tuple[str, ...], threading.Thread] = {}
_IMPORT = re.compile(r"^\s*from (vehicle_agent(?:\.\w+)+) import|^\s*import (vehicle_agent(?:\.\w+)+)", re.MULTILINE)


def _module_file(name: str) -> Path | None:
    parts = name.split(".")[1:]
    base = PACKAGE_ROOT.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def kernel_sources() -> list[Path]:
    """The kernel modules (those that import numba) and the package modules they import from."""
    files = sorted(p for p in PACKAGE_ROOT.rglob("*.py") if "__pycache__" not in p.parts)
    kernels = [p for p in files if p.name != "__init__.py" or p.parent != PACKAGE_ROOT]
    kernels = [p for p in kernels if re.search(r"^\s*(from numba|import numba)", p.read_text(encoding="utf-8"), re.MULTILINE)]
    sources = set(kernels)
    for path in kernels:
        for match in _IMPORT.finditer(path.read_text(encoding="utf-8")):
            found = _module_file(match.group(1) or match.group(2))
            if found is not None:
                sources.add(found)
    return sorted(sources)


def source_digest() -> str:
    """Digest of the kernel sources, the numba, numpy and scipy versions and the Python version
    (16 hex digits)."""
    digest = hashlib.sha256()
    for package in _VERSIONED:
        try:
            digest.update(f"{package}=={metadata.version(package)};".encode())
        except metadata.PackageNotFoundError:
            digest.update(f"no-{package};".encode())
    digest.update(sys.version.encode())
    for path in kernel_sources():
        digest.update(str(path.relative_to(PACKAGE_ROOT)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def cache_dir(digest: str | None = None) -> str:
    """Where this installation's compiled kernels are cached (a user cache directory: numba's
    default, next to the sources, would leave files inside site-packages that outlive an uninstall);
    digest: `source_digest()`, when the caller has it already."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "collab-late-fusion" / "numba" / (digest or source_digest()))


def install_shipped_cache(target: Path, digest: str, shipped_root: Path = SHIPPED_CACHE) -> bool:
    """Copy the shipped cache of `digest` to `target` (this installation's cache directory) when
    target does not exist yet; True when this call installed it. Atomic: the files are copied to a
    temporary directory beside target and renamed into place, so a process that loses the race
    (its rename fails) uses the winner's copy, and no process ever sees half a cache."""
    shipped = shipped_root / digest
    if target.exists() or not shipped.is_dir():
        return False  # a cache there already (complete or being compiled), or none shipped for these sources
    staging: Path | None = None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
        shutil.copytree(shipped, staging, dirs_exist_ok=True)
        os.rename(staging, target)
    except OSError:  # lost the race, or an unwritable cache directory: the kernels compile on first use
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        return False
    return True


def warm_up_step(name: str) -> Callable[[Callable[[], None]], Callable[[], None]]:
    """Register `function` as the warm-up of step `name` (one of STEP_MODULES)."""
    if name not in STEP_MODULES:
        raise ValueError(f"unknown warm-up step {name!r}; known: {sorted(STEP_MODULES)}")

    def register(function: Callable[[], None]) -> Callable[[], None]:
        _STEPS[name] = function
        return function

    return register


def mark_loaded_for_children() -> None:
    """Tell the processes this one starts from now on that the steps it loaded are in its cache
    (LOADED_ENV in the environment they inherit): they load them under a shared lock."""
    cache = os.environ.get("NUMBA_CACHE_DIR", "")
    if cache and _DONE:
        os.environ[LOADED_ENV] = json.dumps({"cache": cache, "steps": sorted(_DONE)})


def _loaded_by_parent(steps: Iterable[str]) -> bool:
    """Whether the process that started this one loaded every step of `steps` from this very cache."""
    try:
        marked = json.loads(os.environ.get(LOADED_ENV, "{}"))
        return bool(marked) and marked["cache"] == os.environ.get("NUMBA_CACHE_DIR") and set(steps) <= set(marked["steps"])
    except (ValueError, KeyError, TypeError):
        return False  # a malformed mark: take the exclusive lock, as without one


def warm_up(steps: Iterable[str] = ALL_STEPS) -> None:
    """Load (or compile, once per installation) the kernels of the given steps, under the lock:
    shared where the parent process loaded them from this cache (they are on disk: a fleet's agents
    load side by side), exclusive otherwise (one process compiles, the others then load)."""
    wanted = [s for s in steps if s not in _DONE]
    for step in wanted:
        if step not in STEP_MODULES:
            raise ValueError(f"unknown warm-up step {step!r}; known: {sorted(STEP_MODULES)}")
    if not wanted:
        return
    from vehicle_agent import scipy_parts

    # numba's CPU target set-up (on the first kernel loaded) imports scipy.linalg.cython_blas: this
    # one extension, not scipy.linalg's __init__ with it (~26 MB less per agent)
    with scipy_parts.cython_blas_alone(), compile_lock(shared=_loaded_by_parent(wanted)):
        for step in wanted:
            if step not in _STEPS:
                importlib.import_module(STEP_MODULES[step])
            _STEPS[step]()
            _DONE.add(step)


def start_warm_up(steps: Iterable[str]) -> threading.Thread | None:
    """`warm_up(steps)` on a background thread (one per process and set of steps), so that a
    process that has to compile still comes up at once; None when they are loaded already."""
    wanted = tuple(sorted(s for s in steps if s not in _DONE))
    if not wanted:
        return None
    thread = _THREADS.get(wanted)
    if thread is None:
        thread = threading.Thread(target=_warm_up_quietly, args=(wanted,), name=f"warm-up-{'+'.join(wanted)}", daemon=True)
        _THREADS[wanted] = thread
        thread.start()
    return thread


def _warm_up_quietly(steps: tuple[str, ...]) -> None:
    try:
        warm_up(steps)
    except Exception as error:  # noqa: BLE001 - a failed warm-up only means the first call compiles instead
        warnings.warn(f"compiled kernels warm-up failed: {error!r}", RuntimeWarning, stacklevel=1)


@contextlib.contextmanager
def compile_lock(shared: bool = False) -> Iterator[None]:
    """A lock held by every process of this machine that uses the same kernel cache (a no-op where
    none can be had): exclusive to compile, shared to load what is known to be cached. Keyed by the
    cache directory: a process never waits for another installation (other sources, another
    user) compiling its own."""
    cache = hashlib.sha1(os.environ.get("NUMBA_CACHE_DIR", "").encode()).hexdigest()[:16]
    try:
        import fcntl

        handle = open(os.path.join(tempfile.gettempdir(), f"collab-late-fusion-numba-{cache}.lock"), "a")  # noqa: SIM115 (closed below)
    except (ImportError, OSError):
        yield
        return
    with handle:
        fcntl.flock(handle, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def kernel_array(arr: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """arr as a writable C-contiguous array of dtype (a copy only where needed): numba compiles one
    specialization per dtype, layout and read-only flag, so every kernel input is normalized."""
    if arr.dtype == dtype and arr.flags.c_contiguous and arr.flags.writeable:
        return arr
    return np.array(arr, dtype=dtype, order="C")
