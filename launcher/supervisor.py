"""Process supervision: spawn each agent as its own OS process, watch it, reap it.

Shutdown follows the usual ladder: a stop message (sent by the caller), then waiting for a
grace period, then SIGTERM, then SIGKILL. Nothing is left running when `close` returns.

Standby. A restart that starts a new interpreter waits for its imports (most of a vehicle's
1.5 s start-up). `start_standby(module)` starts one process of that module ahead of need, with
`--standby`: it imports everything and loads the compiled kernels, then waits for one line on its
stdin naming its config and log (`activation_line`). `restart` hands a waiting standby the dead
process's config instead of starting a new interpreter, when one is ready (and `spawn` does, for a
realtime vehicle joining a running fleet, when asked).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

IMPORT_ROOT = Path(__file__).resolve().parents[1]  # where `launcher` and `vehicle_agent` are imported from


@dataclasses.dataclass
class ManagedProcess:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    module: str
    config_path: Path
    starts: int = 1  # 1 + the restarts

    @property
    def pid(self) -> int:
        return int(self.popen.pid)


def activation_line(config_path: Path, log_path: Path) -> bytes:
    """What a standby reads on its stdin to become a process: its config, and the log to append to."""
    return (json.dumps({"config": str(config_path), "log": str(log_path)}) + "\n").encode()


@dataclasses.dataclass
class _Standby:
    module: str
    popen: subprocess.Popen[bytes]
    log_file: IO[bytes]


class Supervisor:
    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.processes: dict[str, ManagedProcess] = {}
        self._standby: _Standby | None = None
        self.standbys_used = 0  # starts that took a waiting standby instead of a new interpreter

    def spawn(self, name: str, module: str, config_path: Path, use_standby: bool = False) -> ManagedProcess:
        """Start `python -m module --config config_path`; stdout and stderr go to logs/<name>.log.
        use_standby: hand the config to a waiting standby of `module` if there is one."""
        if name in self.processes:
            raise ValueError(f"a process named {name!r} is already running")
        process = (self._activate_standby(name, module, config_path) if use_standby else None) or self._start(name, module, config_path)
        self.processes[name] = process
        return process

    def restart(self, name: str) -> ManagedProcess:
        """Start `name` again with its module and config, once its previous process has exited
        (ValueError while it still runs); its log continues in the same file."""
        old = self.processes[name]
        if old.popen.poll() is None:
            raise ValueError(f"{name} is still running (pid {old.pid})")
        old.log_file.close()
        process = self._activate_standby(name, old.module, old.config_path) or self._start(name, old.module, old.config_path)
        process.starts = old.starts + 1
        self.processes[name] = process
        return process

    def start_standby(self, module: str) -> None:
        """Have one process of `module` imported and waiting (see the module docstring); its output
        goes to logs/standby.log until it is activated. A no-op while one is waiting."""
        if self._standby is not None and self._standby.popen.poll() is None:
            return
        self._discard_standby()
        log_file = open(self.log_dir / "standby.log", "ab")  # noqa: SIM115 -- closed when the standby is reaped
        popen = self._popen([sys.executable, "-P", "-m", module, "--standby"], log_file, subprocess.PIPE)
        self._standby = _Standby(module, popen, log_file)

    def _activate_standby(self, name: str, module: str, config_path: Path) -> ManagedProcess | None:
        standby = self._standby
        if standby is None or standby.module != module or standby.popen.poll() is not None or standby.popen.stdin is None:
            return None
        self._standby = None
        log_path = self.log_dir / f"{name}.log"
        try:
            standby.popen.stdin.write(activation_line(config_path, log_path))
            standby.popen.stdin.close()
        except OSError:  # it died between the poll and the write: a new interpreter after all
            self._reap_standby(standby)
            return None
        self.standbys_used += 1
        # the process appends to log_path itself; the standby log's handle is closed when it is reaped
        return ManagedProcess(name, standby.popen, log_path, standby.log_file, module, Path(config_path))

    def _discard_standby(self) -> None:
        if self._standby is not None:
            self._reap_standby(self._standby)
            self._standby = None

    @staticmethod
    def _reap_standby(standby: _Standby) -> None:
        if standby.popen.stdin is not None and not standby.popen.stdin.closed:
            with contextlib.suppress(OSError):
                standby.popen.stdin.close()  # EOF: a waiting standby exits by itself
        try:
            standby.popen.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            standby.popen.kill()
            standby.popen.wait()
        standby.log_file.close()

    def _start(self, name: str, module: str, config_path: Path) -> ManagedProcess:
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "ab")  # noqa: SIM115 -- the child's stdout/stderr for its lifetime, closed when it is reaped
        popen = self._popen([sys.executable, "-P", "-m", module, "--config", str(config_path)], log_file, subprocess.DEVNULL)
        return ManagedProcess(name, popen, log_path, log_file, module, Path(config_path))

    @staticmethod
    def _popen(command: list[str], log_file: IO[bytes], stdin: int) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        # One BLAS thread per agent: the fleet shares the machine's cores.
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        # The children import the very package copy the launcher runs from, never one that the
        # working directory happens to hold (`pip install . && launch-scenario run` from a checkout
        # would otherwise run the agents from the checkout: other source paths, so another numba
        # cache than the one the launcher just warmed up, and every agent compiling in its first tick).
        env["PYTHONPATH"] = os.pathsep.join([str(IMPORT_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        return subprocess.Popen(
            command,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            stdin=stdin,
            env=env,
            start_new_session=True,  # a Ctrl-C in the launcher's terminal reaches only the launcher
        )

    def failures(self) -> dict[str, int]:
        """Processes that already exited, with their exit codes (any exit before stop is a failure)."""
        return {name: code for name, p in self.processes.items() if (code := p.popen.poll()) is not None}

    def wait_all(self, timeout_s: float) -> dict[str, int | None]:
        """Wait up to `timeout_s` for every process to exit by itself; exit codes (None: still running)."""
        deadline = time.monotonic() + timeout_s
        for process in self.processes.values():
            remaining = max(deadline - time.monotonic(), 0.0)
            try:
                process.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                pass
        return {name: p.popen.poll() for name, p in self.processes.items()}

    def close(self, grace_s: float = 5.0) -> dict[str, int]:
        """Terminate whatever still runs (SIGTERM, then SIGKILL after `grace_s`) and reap all."""
        self._discard_standby()
        for process in self.processes.values():
            if process.popen.poll() is None:
                process.popen.terminate()
        deadline = time.monotonic() + grace_s
        for process in self.processes.values():
            try:
                process.popen.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                process.popen.kill()
                process.popen.wait()
        for process in self.processes.values():
            process.log_file.close()
        return {name: int(p.popen.returncode) for name, p in self.processes.items()}

    def log_tail(self, name: str, n_lines: int = 5) -> str:
        try:
            lines = self.processes[name].log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n_lines:])
