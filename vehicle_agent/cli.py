"""`vehicle-agent --config FILE`: run one intelligent vehicle as its own process."""

from __future__ import annotations

import cProfile
import os
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help="Run one intelligent vehicle of a fleet (normally started by launch-scenario).")


@app.command()
def main(
    config: Path = typer.Option(..., "--config", exists=True, dir_okay=False, help="Agent config JSON written by the launcher."),
) -> None:
    from vehicle_agent.config import AgentConfig
    from vehicle_agent.process import install_sigterm_exit, log
    from vehicle_agent.runtime import AgentRuntime

    install_sigterm_exit()
    try:
        agent_config = AgentConfig.load(config)
    except (ValueError, FileNotFoundError) as error:
        typer.echo(f"vehicle-agent: {error}", err=True)
        raise typer.Exit(2) from error
    # VEHICLE_AGENT_PROFILE=DIR: each agent writes a cProfile of its run to DIR/<vehicle>.prof
    profile_dir = os.environ.get("VEHICLE_AGENT_PROFILE")
    profiler = cProfile.Profile() if profile_dir else None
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


def entry_point() -> None:
    app()


if __name__ == "__main__":
    entry_point()
