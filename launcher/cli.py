"""`launch-scenario`: run a fleet on a scenario and score it; list the available scenarios."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console

from launcher.scenarios import DEFAULT_SCENARIO, SOURCES
from vehicle_agent.config import RunMode

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Launch a fleet of vehicle-agent processes on a scenario and evaluate it.")
# A pipe or CI log gets a wide fixed width, so the results table is not squeezed to 80 columns.
console = Console() if sys.stdout.isatty() else Console(width=160)
error_console = Console(stderr=True)


@app.command()
def run(
    scenario: str = typer.Option(DEFAULT_SCENARIO, "--scenario", help="Scenario spec, e.g. builtin:urban or file:scene.npz."),
    seed: int = typer.Option(0, "--seed", help="Run seed: drives the procedural scenario and every random draw."),
    mode: RunMode = typer.Option(RunMode.LOCKSTEP, "--mode", case_sensitive=False, help="lockstep (deterministic tick barrier) or realtime (wall clock)."),
    out: Path | None = typer.Option(None, "--out", help="Run directory (default: runs/<time>_<scenario>_seed<N>_<mode>)."),
    fleet: Path | None = typer.Option(None, "--fleet", exists=True, dir_okay=False, help="Fleet file (TOML) with per-vehicle settings."),
    fusion: str | None = typer.Option(None, "--fusion", help="Turn on collaborative fusion for every vehicle with this fuser: gp, gp-exact, ivw or none."),
    iou_threshold: float = typer.Option(0.5, "--iou-threshold", help="BEV IoU needed to match a forecast box to a ground-truth box."),
    startup_timeout_s: float = typer.Option(30.0, "--startup-timeout", help="Seconds every process gets to come up."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Run one scenario with one OS process per intelligent vehicle, then print its results table."""
    from launcher.evaluation.evaluate import EvaluationConfig
    from launcher.evaluation.report import print_table
    from launcher.run import RunFailure, RunOptions, run_scenario

    try:
        options = RunOptions(
            scenario=scenario, seed=seed, mode=mode, out_dir=out, fleet_path=fleet, fusion_method=fusion,
            startup_timeout_s=startup_timeout_s, evaluation=EvaluationConfig(iou_threshold=iou_threshold), show_progress=progress,
        )
        metrics = run_scenario(options, error_console)
    except (ValueError, FileNotFoundError) as error:
        error_console.print(f"[red]error:[/red] {error}")
        raise typer.Exit(2) from error
    except RunFailure as error:
        error_console.print(f"[red]run failed:[/red] {error}")
        raise typer.Exit(1) from error
    print_table(metrics, console)
    console.print(f"results in {metrics['run_dir']}/metrics.json")


@app.command("list")
def list_scenarios() -> None:
    """Show the scenario sources that --scenario accepts."""
    for source in SOURCES.values():
        console.print(f"{source.summary}")


def entry_point() -> None:
    app()


if __name__ == "__main__":
    sys.exit(app())
