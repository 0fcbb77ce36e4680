"""PEP 517 build backend: setuptools' own, plus the compiled numba kernels in the wheel.

Compiling the kernels takes about a minute of CPU (codec, collaboration and gp-fusion steps, see
`vehicle_agent.compiled`), which a first run after `pip install .` would otherwise spend before
its fleet starts. A wheel build (not an editable one: those compile on first use, as CI does)
therefore installs what the kernel modules import (`get_requires_for_build_wheel`), compiles every
warm-up step against the build tree, each step in its own process and all at once, and ships the
resulting cache as package data under `vehicle_agent/_kernel_cache/<source digest>/`. The package
copies it into the user cache directory on first import; the cache layout is independent of where
the sources lie (`vehicle_agent.numba_locator`), so a cache built here is valid in site-packages.

A failed compile never fails the install: the build prints one warning and the wheel has no cache.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from setuptools import build_meta as _setuptools
from setuptools.build_meta import *  # every hook not overridden below is setuptools' own
from setuptools.command.build_py import build_py as _build_py

# what `compiled.warm_up()` imports beside the standard library (checked in a fresh interpreter),
# installed with the specs of [project] dependencies
KERNEL_REQUIREMENTS = ("numba", "numpy", "scipy", "pyyaml", "cryptography", "pynacl", "flatbuffers", "zstandard")
COMPILE_TIMEOUT_S = 1800.0  # per step; a 2-core machine compiles the slowest step in about 2 min
_PROBE = "from vehicle_agent import compiled; print(compiled.source_digest()); print(*compiled.ALL_STEPS)"
_WARM_UP = "from vehicle_agent import compiled; compiled.warm_up({steps})"


def _requirement_name(spec: str) -> str:
    match = re.match(r"[A-Za-z0-9._-]+", spec)
    return (match.group() if match else spec).lower().replace("_", "-")


def kernel_requirements(pyproject: Path = Path("pyproject.toml")) -> list[str]:
    """The [project] dependencies that compiling the kernels needs, with their specs there."""
    dependencies = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["dependencies"]
    return [spec for spec in dependencies if _requirement_name(spec) in KERNEL_REQUIREMENTS]


def get_requires_for_build_wheel(config_settings: dict[str, Any] | None = None) -> list[str]:
    # get_requires_for_build_editable stays setuptools' own: an editable install compiles on first use
    return [*_setuptools.get_requires_for_build_wheel(config_settings), *kernel_requirements()]


def _python(code: str, build_lib: Path, numba_cache: Path, tmp: Path) -> subprocess.Popen[str]:
    """`python -c code` against the build tree. Its own NUMBA_CACHE_DIR keeps the user cache out of
    it (and skips the shipped-cache copy) and gives it its own compile lock, so that the steps
    compile in parallel; the build environment's PYTHONPATH (pip's isolation) stays behind ours."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(numba_cache))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(build_lib), os.environ.get("PYTHONPATH", "")) if p)
    tmp.mkdir(parents=True, exist_ok=True)
    # cwd: the temporary directory, so that `-c` puts no source checkout ahead of the build tree
    return subprocess.Popen([sys.executable, "-c", code], env=env, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(process: subprocess.Popen[str], what: str) -> str:
    try:
        out, _ = process.communicate(timeout=COMPILE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
        raise RuntimeError(f"{what}: no result after {COMPILE_TIMEOUT_S:.0f} s") from None
    if process.returncode != 0:
        tail = "\n".join(out.strip().splitlines()[-5:])
        raise RuntimeError(f"{what} failed (exit {process.returncode}):\n{tail}")
    return out


def merge_caches(step_caches: list[Path], merged: Path) -> None:
    """Merge per-step numba caches into one directory. A function's index (.nbi) and its data files
    (.N.nbc) are one unit: one step's set is taken whole (the first that has it), never mixed with
    another step's, whose index numbers its overloads differently."""
    taken: set[str] = set()
    for cache in step_caches:
        files = sorted(p for p in cache.rglob("*") if p.is_file())
        groups: dict[str, list[Path]] = {}
        for path in files:
            relative = path.relative_to(cache).as_posix()
            groups.setdefault(re.sub(r"(\.\d+)?\.nb[ic]$", "", relative), []).append(path)
        for key, paths in groups.items():
            if key in taken:
                continue
            taken.add(key)
            for path in paths:
                destination = merged / path.relative_to(cache)
                destination.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, destination)


def build_kernel_cache(build_lib: Path) -> Path:
    """Compile every warm-up step against the package in build_lib and put the cache in its
    `vehicle_agent/_kernel_cache/<digest>`; returns that directory. Raises on any failure."""
    build_lib = build_lib.resolve()
    with tempfile.TemporaryDirectory(prefix="kernel-cache-") as scratch:
        root = Path(scratch)
        digest, steps_line = _finish(_python(_PROBE, build_lib, root / "probe-cache", root / "probe"), "kernel digest").split("\n")[:2]
        steps = steps_line.split()
        print(f"compiling the numba kernels ({', '.join(steps)}) in parallel, for the wheel's kernel cache ...", flush=True)
        started = time.monotonic()
        running = {step: _python(_WARM_UP.format(steps=[step]), build_lib, root / step / "cache", root / step / "tmp") for step in steps}
        for step, process in running.items():
            _finish(process, f"compiling kernel step {step!r}")
            print(f"  {step}: done at {time.monotonic() - started:.0f} s", flush=True)
        merged = root / "merged"
        merge_caches([root / step / "cache" for step in steps if (root / step / "cache").is_dir()], merged)
        # one process loads every step from the merged cache: a check that it is complete (anything
        # missing compiles into it here, not on the user's first run)
        check = _python(_WARM_UP.format(steps=steps), build_lib, merged, root / "check")
        _finish(check, "loading the merged kernel cache")
        shipped = build_lib / "vehicle_agent" / "_kernel_cache" / digest.strip()
        shutil.copytree(merged, shipped)
        size_mb = sum(p.stat().st_size for p in shipped.rglob("*") if p.is_file()) / 1e6
        print(f"kernel cache: {size_mb:.1f} MB in {shipped} ({time.monotonic() - started:.0f} s)", flush=True)
        return shipped


class build_py(_build_py):  # named as setuptools' command
    """setuptools' build_py, then (for a wheel, not an editable install) the kernel cache."""

    def run(self) -> None:
        super().run()
        shipped_root = Path(self.build_lib) / "vehicle_agent" / "_kernel_cache"
        shutil.rmtree(shipped_root, ignore_errors=True)  # a previous build's cache (other sources) never ships
        if self.editable_mode:
            return
        try:
            build_kernel_cache(Path(self.build_lib).resolve())  # absolute: the compiles run elsewhere
        except (OSError, RuntimeError, ValueError, subprocess.SubprocessError) as error:
            shutil.rmtree(shipped_root, ignore_errors=True)
            print(
                f"WARNING: the wheel ships no compiled kernels ({error}); the first run compiles them instead (about a minute)",
                file=sys.stderr,
                flush=True,
            )
