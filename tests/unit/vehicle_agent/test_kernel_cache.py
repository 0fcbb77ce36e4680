"""The compiled kernels' cache is path-independent and a shipped one is copied in once (issue 17):
the numba locator maps two copies of the sources to one cache path and leaves other files to
numba; `install_shipped_cache` copies the wheel's cache of this digest only, once, atomically; the
compile lock serializes the processes of one cache only."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest

from vehicle_agent import compiled
from vehicle_agent.numba_locator import PackageCacheLocator, package_subpath

REPO = Path(__file__).resolve().parents[3]


def _fake_function(line: int = 7) -> SimpleNamespace:
    return SimpleNamespace(__code__=SimpleNamespace(co_firstlineno=line))


def _source_copy(root: Path) -> Path:
    """A copy of the package's codec sources (the kernel module and its package __init__ files)."""
    for relative in ("vehicle_agent/__init__.py", "vehicle_agent/codec/__init__.py", "vehicle_agent/codec/plane_kernels.py"):
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / relative, root / relative)
    return root / "vehicle_agent" / "codec" / "plane_kernels.py"


def test_two_copies_of_the_sources_share_one_cache_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from numba.core import config

    monkeypatch.setattr(config, "CACHE_DIR", str(tmp_path / "cache"))
    first = _source_copy(tmp_path / "site-a")
    second = _source_copy(tmp_path / "deeper" / "site-b")
    paths = []
    for source in (first, second):
        locator = PackageCacheLocator.from_function(_fake_function(), str(source))
        assert locator is not None
        paths.append(locator.get_cache_path())
    assert paths[0] == paths[1] == str(tmp_path / "cache" / "vehicle_agent" / "codec")
    assert os.path.isdir(paths[0])  # created by numba's ensure_cache_path
    # numba's own source stamp (a content hash) agrees for the two copies, so one index serves both
    a = PackageCacheLocator.from_function(_fake_function(), str(first))
    b = PackageCacheLocator.from_function(_fake_function(), str(second))
    assert a is not None and b is not None and a.get_source_stamp() == b.get_source_stamp()
    assert package_subpath(str(first.parents[1] / "__init__.py")) == "vehicle_agent"


def test_files_outside_the_package_are_left_to_numba(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from numba.core import config

    monkeypatch.setattr(config, "CACHE_DIR", str(tmp_path / "cache"))
    other = tmp_path / "other_pkg" / "kernels.py"  # another package's module
    other.parent.mkdir()
    (other.parent / "__init__.py").write_text("")
    other.write_text("x = 1\n")
    loose = tmp_path / "script.py"  # a module in no package at all
    loose.write_text("x = 1\n")
    for source in (other, loose, tmp_path / "missing" / "vehicle_agent" / "gone.py"):
        assert PackageCacheLocator.from_function(_fake_function(), str(source)) is None
    assert not (tmp_path / "cache").exists()


def test_numba_uses_the_locator_for_the_package_kernels() -> None:
    # vehicle_agent/__init__.py put it first, before numba was imported
    assert os.environ["NUMBA_CACHE_LOCATOR_CLASSES"].split(",")[0] == "vehicle_agent.numba_locator.PackageCacheLocator"
    for name in os.environ["NUMBA_CACHE_LOCATOR_CLASSES"].split(",")[1:]:
        assert hasattr(importlib.import_module("numba.core.caching"), name)
    from vehicle_agent.codec import plane_kernels

    kernel = plane_kernels.pack_into
    locator = kernel._cache._impl.locator
    assert isinstance(locator, PackageCacheLocator)
    assert Path(locator.get_cache_path()) == Path(os.environ["NUMBA_CACHE_DIR"]) / "vehicle_agent" / "codec"


def _shipped(root: Path, digest: str) -> Path:
    files = {"vehicle_agent/codec/k.f-1.py311.nbi": b"index", "vehicle_agent/codec/k.f-1.py311.1.nbc": b"data" * 100}
    for relative, content in files.items():
        (root / digest / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / digest / relative).write_bytes(content)
    return root


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_shipped_cache_is_copied_once(tmp_path: Path) -> None:
    shipped = _shipped(tmp_path / "wheel", "d1")
    target = tmp_path / "user" / "collab-late-fusion" / "numba" / "d1"
    assert compiled.install_shipped_cache(target, "d1", shipped)
    assert _tree(target) == _tree(shipped / "d1")
    assert sorted(p.name for p in target.parent.iterdir()) == ["d1"]  # no staging directory left behind
    # a later call (another process, or a later run) finds it in place and copies nothing
    (target / "vehicle_agent" / "codec" / "k.f-1.py311.2.nbc").write_bytes(b"compiled later")
    assert not compiled.install_shipped_cache(target, "d1", shipped)
    assert (target / "vehicle_agent" / "codec" / "k.f-1.py311.2.nbc").read_bytes() == b"compiled later"


def test_losing_the_race_keeps_the_winners_complete_copy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shipped = _shipped(tmp_path / "wheel", "d1")
    target = tmp_path / "user" / "d1"
    winner = _shipped(tmp_path / "winner", "d1") / "d1"
    (winner / "vehicle_agent" / "codec" / "k.f-1.py311.nbi").write_bytes(b"the winner's index")
    real_rename = os.rename

    def rename_after_another_process_won(source: str | Path, destination: str | Path) -> None:
        shutil.copytree(winner, target)  # the other process renamed its complete copy into place first
        real_rename(source, destination)

    monkeypatch.setattr(compiled.os, "rename", rename_after_another_process_won)
    assert not compiled.install_shipped_cache(target, "d1", shipped)
    assert _tree(target) == _tree(winner)  # untouched: no mix of the two copies
    assert sorted(p.name for p in target.parent.iterdir()) == ["d1"]  # the loser's staging copy is gone


def test_a_cache_shipped_for_other_sources_is_never_used(tmp_path: Path) -> None:
    shipped = _shipped(tmp_path / "wheel", "other-digest")
    target = tmp_path / "user" / "d1"
    assert not compiled.install_shipped_cache(target, "d1", shipped)
    assert not target.exists()
    assert not compiled.install_shipped_cache(target, "d1", tmp_path / "no-wheel-cache")  # an editable install
    assert not target.exists()


def test_digest_covers_numpy_and_scipy_versions(monkeypatch: pytest.MonkeyPatch) -> None:
    baseline = compiled.source_digest()
    real_version = compiled.metadata.version
    for package in ("numba", "numpy", "scipy"):
        monkeypatch.setattr(compiled.metadata, "version", lambda name, p=package: "0.0.0" if name == p else real_version(name))
        assert compiled.source_digest() != baseline, package
    monkeypatch.setattr(compiled.metadata, "version", real_version)
    assert compiled.source_digest() == baseline


@pytest.fixture
def backend() -> Iterator[ModuleType]:
    spec = importlib.util.spec_from_file_location("kernel_cache_build", REPO / "build_backend" / "kernel_cache_build.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("kernel_cache_build", None)


def test_build_backend_requires_what_the_kernels_import(backend: ModuleType) -> None:
    from setuptools import build_meta

    wanted = backend.kernel_requirements(REPO / "pyproject.toml")
    names = sorted(backend._requirement_name(s) for s in wanted)
    assert names == sorted(backend.KERNEL_REQUIREMENTS)
    assert "numba==0.68.1" in wanted and "zstandard==0.26.0" in wanted  # the specs of [project] dependencies
    # an editable install adds nothing: it compiles on first use
    assert backend.get_requires_for_build_editable is build_meta.get_requires_for_build_editable
    assert backend.build_wheel is build_meta.build_wheel


def test_merging_step_caches_keeps_each_function_from_one_step(tmp_path: Path, backend: ModuleType) -> None:
    first, second = tmp_path / "codec", tmp_path / "collaboration"
    for root, tag in ((first, b"A"), (second, b"B")):
        for name in ("m.shared-3.py311.nbi", "m.shared-3.py311.1.nbc"):
            (root / "vehicle_agent" / name).parent.mkdir(parents=True, exist_ok=True)
            (root / "vehicle_agent" / name).write_bytes(tag)
    (second / "vehicle_agent" / "m.shared-3.py311.2.nbc").write_bytes(b"B")  # only the second step's index names it
    (second / "vehicle_agent" / "sub").mkdir()
    (second / "vehicle_agent" / "sub" / "n.own-9.py311.nbi").write_bytes(b"B")
    backend.merge_caches([first, second], tmp_path / "merged")
    assert _tree(tmp_path / "merged") == {
        "vehicle_agent/m.shared-3.py311.nbi": b"A",
        "vehicle_agent/m.shared-3.py311.1.nbc": b"A",
        "vehicle_agent/sub/n.own-9.py311.nbi": b"B",
    }


_TAKE_LOCK = "from vehicle_agent import compiled\nwith compiled.compile_lock():\n    print('locked')"
_TAKE_SHARED = "from vehicle_agent import compiled\nwith compiled.compile_lock(shared=True):\n    print('locked')"


def _takes_it_at_once(code: str, env: dict[str, str]) -> None:
    """Another process runs `code` (a lock taken) and gets the lock while this one holds its own."""
    taken = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True, timeout=60)
    assert taken.stdout.strip() == "locked"


def _start_held_up(code: str, env: dict[str, str]) -> subprocess.Popen[str]:
    """Another process runs `code` and is still waiting for the lock 3 s later (the caller releases
    its own, then checks it got it: `_gets_it_after`)."""
    waiting = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)
    try:
        waiting.wait(timeout=3.0)
    except subprocess.TimeoutExpired:
        pass
    assert waiting.returncode is None
    return waiting


def _gets_it_after(waiting: subprocess.Popen[str]) -> None:
    assert waiting.communicate(timeout=60)[0].strip() == "locked"


def test_the_compile_lock_is_one_per_cache_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache-a"))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with compiled.compile_lock():
        # another cache (another installation) is not held up by this one's lock ...
        _takes_it_at_once(_TAKE_LOCK, {**env, "NUMBA_CACHE_DIR": str(tmp_path / "cache-b")})
        # ... a process of the same cache waits until it is released
        same = _start_held_up(_TAKE_LOCK, env)
    _gets_it_after(same)


def test_loads_of_what_the_parent_loaded_share_the_lock_and_a_compile_waits_for_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with compiled.compile_lock(shared=True):  # one process loading
        _takes_it_at_once(_TAKE_SHARED, env)  # another load goes ahead at once ...
        compiler = _start_held_up(_TAKE_LOCK, env)  # ... a compile (the exclusive lock) waits until the loads are done
    _gets_it_after(compiler)


def test_a_process_loads_under_the_shared_lock_only_what_its_parent_loaded_from_the_same_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv(compiled.LOADED_ENV, raising=False)
    assert not compiled._loaded_by_parent(["codec"])  # no mark: the exclusive lock
    monkeypatch.setattr(compiled, "_DONE", {"codec", "collaboration"})
    compiled.mark_loaded_for_children()
    assert compiled._loaded_by_parent(["codec"]) and compiled._loaded_by_parent(["codec", "collaboration"])
    assert not compiled._loaded_by_parent(["gp-fusion"])  # a step the parent did not load
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "other"))  # another installation's cache
    assert not compiled._loaded_by_parent(["codec"])
    monkeypatch.setenv(compiled.LOADED_ENV, "not json")
    assert not compiled._loaded_by_parent(["codec"])


_STEP_IMPORTS = """
import importlib, json, sys
from importlib import metadata
from vehicle_agent import compiled
for module in compiled.STEP_MODULES.values():
    importlib.import_module(module)
top = {name.split(".")[0] for name in sys.modules}
distributions = metadata.packages_distributions()
print(json.dumps(sorted({dist for name in top for dist in distributions.get(name, [])})))
"""


def test_the_build_backend_installs_every_distribution_the_kernel_steps_import(backend: ModuleType) -> None:
    """What importing the warm-up steps pulls in, of the project's dependencies, must be in the
    wheel build's environment (KERNEL_REQUIREMENTS): else the install-time compile fails and the
    wheel ships no kernels."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", _STEP_IMPORTS], env=env, check=True, capture_output=True, text=True, timeout=120)
    imported = {backend._requirement_name(name) for name in json.loads(result.stdout)}
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"]
    declared = {backend._requirement_name(spec) for spec in dependencies}
    assert imported & declared <= set(backend.KERNEL_REQUIREMENTS), sorted(imported & declared)
