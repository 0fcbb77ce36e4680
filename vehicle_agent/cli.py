"""`vehicle-agent --config FILE`: run one intelligent vehicle as its own process.

`vehicle-agent --standby` is a process started ahead of need (launcher/supervisor.py): it imports
the runtime and loads the compiled kernels, then waits for one JSON line on stdin,
{"config": PATH, "log": PATH}, and runs that vehicle, its output appended to that log. End of
input before that line: it exits 0 (the launcher needed no standby).
"""

from __future__ import annotations

import cProfile
import json
import os
import sys
import time
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help="Run one intelligent vehicle of a fleet (normally started by launch-scenario).")


@app.command()
def main(
    config: Path | None = typer.Option(None, "--config", exists=True, dir_okay=False, help="Agent config JSON written by the launcher."),
    standby: bool = typer.Option(False, "--standby", help="Import and load everything, then read the config to run from stdin."),
) -> None:
    if (config is None) == (not standby):
        typer.echo("vehicle-agent: give exactly one of --config FILE and --standby", err=True)
        raise typer.Exit(2)
    from vehicle_agent.config import AgentConfig
    from vehicle_agent.process import exit_when_orphaned, install_sigterm_exit, log
    from vehicle_agent.runtime import AgentRuntime

    install_sigterm_exit()
    exit_when_orphaned()
    if config is None:
        config = _await_activation()
    try:
        agent_config = AgentConfig.load(config)
    except (ValueError, FileNotFoundError) as error:
        typer.echo(f"vehicle-agent: {error}", err=True)
        raise typer.Exit(2) from error
    # VEHICLE_AGENT_PROFILE=DIR: each agent writes a cProfile of its run to DIR/<vehicle>.prof, timed
    # by the wall clock or, with VEHICLE_AGENT_PROFILE_CLOCK=cpu, by the main thread's CPU time (what
    # a fleet sharing the cores pays, without the waits)
    profile_dir = os.environ.get("VEHICLE_AGENT_PROFILE")
    profiler = None
    if profile_dir:
        profiler = cProfile.Profile(time.thread_time) if os.environ.get("VEHICLE_AGENT_PROFILE_CLOCK") == "cpu" else cProfile.Profile()
    try:
        if profiler is not None:
            profiler.enable()
        code = AgentRuntime(agent_config).run()
    except Exception as error:
        log("agent_crashed", error=repr(error))
        raise
    finally:
        if profiler is not None and profile_dir:
            profiler.disable()
            Path(profile_dir).mkdir(parents=True, exist_ok=True)
            profiler.dump_stats(Path(profile_dir) / f"{agent_config.vehicle_id}.prof")
    sys.exit(code)


def _await_activation() -> Path:
    """A standby's wait: the kernels loaded, then the launcher's line; from then on this process is
    the named vehicle, its stdout and stderr appended to the named log."""
    from vehicle_agent import compiled
    from vehicle_agent.process import log

    compiled.warm_up()
    log("standby_ready", pid=os.getpid())
    line = sys.stdin.readline()
    if not line.strip():
        raise typer.Exit(0)
    try:
        request = json.loads(line)
        config_path, log_path = Path(request["config"]), Path(request["log"])
    except (ValueError, KeyError, TypeError) as error:
        typer.echo(f"vehicle-agent --standby: bad activation line {line.strip()!r}: {error!r}", err=True)
        raise typer.Exit(2) from error
    sys.stdout.flush()
    sys.stderr.flush()
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for stream_fd in (1, 2):
        os.dup2(log_fd, stream_fd)
    os.close(log_fd)
    log("standby_activated", config=str(config_path))
    if not config_path.is_file():
        typer.echo(f"vehicle-agent --standby: no config file {config_path}", err=True)
        raise typer.Exit(2)
    return config_path


def entry_point() -> None:
    app()


if __name__ == "__main__":
    entry_point()
