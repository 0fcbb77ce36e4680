"""`launch-scenario`: run a fleet on a scenario and score it; list the available scenarios; convert real data."""

from __future__ import annotations

import dataclasses
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np
import typer

from launcher import predictor_cli
from launcher.cli_support import console, error_console, input_errors_exit, progress_bar_on_stderr
from launcher.fleet import FusionChoice, PhaseChoice
from launcher.lifecycle import FailurePolicy
from launcher.scenarios import DEFAULT_SCENARIO, SOURCES
from vehicle_agent.config import DetectorKind, RunMode
from vehicle_agent.scenario.model import ObjectClass, Scenario

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Launch a fleet of vehicle-agent processes on a scenario and evaluate it."
)


@app.command()
def run(
    scenario: str = typer.Option(DEFAULT_SCENARIO, "--scenario", help="Scenario spec, e.g. builtin:urban or file:scene.npz."),
    seed: int = typer.Option(0, "--seed", help="Run seed: drives the procedural scenario and every random draw."),
    mode: RunMode = typer.Option(
        RunMode.LOCKSTEP, "--mode", case_sensitive=False, help="lockstep (deterministic tick barrier) or realtime (wall clock)."
    ),
    out: Path | None = typer.Option(None, "--out", help="Run directory (default: runs/<time>_<scenario>_seed<N>_<mode>)."),
    fleet: Path | None = typer.Option(None, "--fleet", exists=True, dir_okay=False, help="Fleet file (TOML) with per-vehicle settings."),
    fusion: FusionChoice | None = typer.Option(
        None,
        "--fusion",
        case_sensitive=False,
        help="Fuser of every vehicle (default: the fleet's, else gp); off: no collaboration layer (individual forecasts only).",
    ),
    netem: str | None = typer.Option(
        None,
        "--netem",
        help="V2V channel for every vehicle: none, paper-delay, paper-delay-drop or a profile file (TOML). "
        "Several, comma-separated (e.g. none,paper-delay,paper-delay-drop), run once each and merge into one table (paper Table 6).",
    ),
    phases: PhaseChoice | None = typer.Option(
        None,
        "--phases",
        case_sensitive=False,
        help="Cycle phase of every vehicle: random (drawn from the seed; the default) or aligned (every vehicle at the scenario's "
        "frame times, cycles taking no time: the synchronous world of earlier versions, for comparison).",
    ),
    detector: DetectorKind | None = typer.Option(
        None,
        "--detector",
        case_sensitive=False,
        help="Detector of every vehicle (default: the fleet's, else gt_occ): gt (no occlusion), gt_occ (ray casting), noisy, "
        "replay (a file per vehicle), dataset (what a cooperative dataset says each vehicle saw: opv2v:, v2v4real:, "
        "deepaccident:, v2x-seq:).",
    ),
    protocol: str | None = typer.Option(
        None,
        "--protocol",
        help="The paper's evaluation protocol: 12 (1 s of history, 2 s horizon) or 23 (2 s, 3 s); sets every vehicle's horizon "
        "and scores only agents with that much past (default: the fleet's horizons, any past).",
    ),
    iou_threshold: float = typer.Option(0.5, "--iou-threshold", help="BEV IoU needed to match a forecast box to a ground-truth box."),
    startup_timeout_s: float = typer.Option(
        30.0, "--startup-timeout", help="Seconds every process gets to come up (counted from the last one that did)."
    ),
    tick_timeout_s: float = typer.Option(
        30.0, "--tick-timeout", help="Lockstep: seconds to wait for every vehicle's acknowledgement of a step (more on a loaded machine)."
    ),
    on_failure: FailurePolicy = typer.Option(
        FailurePolicy.CONTINUE,
        "--on-failure",
        case_sensitive=False,
        help="A vehicle that dies: continue (the run goes on without it; its records until then are scored, marked died) "
        "or abort (stop the fleet, score what was collected, exit 1).",
    ),
    restart: int = typer.Option(
        0,
        "--restart",
        help="Realtime: start a vehicle that died again, up to N times (a new process that rejoins the running fleet).",
    ),
    authority_key: Path | None = typer.Option(
        None,
        "--authority-key",
        dir_okay=False,
        help="File with the run authority's Ed25519 key (the 32-byte seed as 64 hex digits), which certifies every vehicle's key "
        "(default: a key derived from --seed, for reproducible test fleets).",
    ),
    revoke: list[str] = typer.Option(
        [], "--revoke", help="Revoke every certificate of this vehicle (repeatable; adds to the fleet file's [revocation])."
    ),
    sender_rate_cap: bool = typer.Option(
        False,
        "--sender-rate-cap/--no-sender-rate-cap",
        help="Realtime on one host: the router passes each Zenoh session at most 10x the fleet's highest broadcast rate on the "
        "forecast keys, so one sender's flood never reaches the receivers. Off by default: on a machine too loaded to keep up, "
        "the router reads a vehicle's packets in bursts and the cap then drops genuine ones (packets.sequence_gaps counts them).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    wide: bool = typer.Option(False, "--wide", help="Print every setting and column (node breakdown, packets, runtimes)."),
    hosts: Path | None = typer.Option(
        None,
        "--hosts",
        exists=True,
        dir_okay=False,
        help="Hosts file (TOML): [hosts.<name>] vehicles = [...] run on that host daemon (launch-scenario host); the rest here.",
    ),
    listen: str | None = typer.Option(
        None,
        "--listen",
        help="Endpoint of this run's Zenoh router, e.g. tcp/10.0.0.1:7447: one the other hosts can reach (default: a free loopback port).",
    ),
) -> None:
    """Run one scenario with one OS process per intelligent vehicle, then print its results table.

    Ctrl-C (or SIGTERM) stops the fleet gracefully and scores what was collected (exit 130)."""
    from launcher.evaluation.evaluate import EvaluationConfig
    from launcher.run import RunFailure, RunInterrupted, RunOptions, run_netem_comparison, run_scenario

    # an orchestrator's stop (SIGTERM) is a Ctrl-C: the fleet stops gracefully, nothing is lost
    signal.signal(signal.SIGTERM, _interrupt)
    with input_errors_exit():
        try:
            options = RunOptions(
                scenario=scenario,
                seed=seed,
                mode=mode,
                out_dir=out,
                fleet_path=fleet,
                fusion_method=fusion.value if fusion is not None else None,
                phases=phases.value if phases is not None else None,
                startup_timeout_s=startup_timeout_s,
                tick_timeout_s=tick_timeout_s,
                evaluation=EvaluationConfig(iou_threshold=iou_threshold),
                show_progress=progress,
                on_failure=on_failure,
                restarts=restart,
                hosts_path=hosts,
                listen=listen,
                authority_key_path=authority_key,
                revoked_vehicles=tuple(revoke),
                detector=detector.value if detector is not None else None,
                protocol=protocol,
                sender_rate_cap=sender_rate_cap,
            )
            profiles = [name.strip() for name in netem.split(",")] if netem else []
            if any(not name for name in profiles):
                raise ValueError(f"--netem {netem!r}: empty profile name in the list")
            if len(profiles) > 1:
                metrics = run_netem_comparison(options, profiles, error_console)
            else:
                metrics = run_scenario(dataclasses.replace(options, netem_profile=profiles[0] if profiles else None), error_console)
        except RunInterrupted as interrupted:
            if interrupted.metrics is not None:
                _print_results(interrupted.metrics, wide)
            when = "" if interrupted.metrics is not None else " before it started"
            error_console.print(f"[yellow]interrupted[/yellow]: the fleet was stopped{when}")
            raise typer.Exit(130) from interrupted
        except RunFailure as error:
            if error.metrics is not None:
                _print_results(error.metrics, wide)
            error_console.print(f"[red]run failed:[/red] {error}")
            raise typer.Exit(1) from error
    _print_results(metrics, wide)


@app.command()
def experiment(
    file: Path | None = typer.Argument(
        None, exists=True, dir_okay=False, help="Experiment file (TOML): scenarios, seeds, settings, sweeps."
    ),
    preset: str | None = typer.Option(None, "--preset", help="Built-in experiment: paper (the paper's five settings)."),
    scenario: list[str] = typer.Option([], "--scenario", help="Scenario spec (repeatable); replaces the file's scenarios."),
    seeds: str | None = typer.Option(None, "--seeds", help="Seeds, e.g. 0-9 or 0,2,5; replaces the file's."),
    jobs: int = typer.Option(1, "--jobs", help="Cells (runs) at a time; each run is one process per vehicle."),
    interval: str = typer.Option("t", "--interval", help="95 % interval over seeds: t (Student's t) or bootstrap (percentile)."),
    out: Path = typer.Option(..., "--out", help="Experiment directory; rerun the same command on it to resume."),
    startup_timeout_s: float = typer.Option(
        120.0, "--startup-timeout", help="Seconds every process of a cell gets to come up (cells share the machine)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar (cells done, time left)."),
) -> None:
    """Run a matrix of scenarios x seeds x settings (each cell a normal run in OUT/cells/) and aggregate
    it: OUT/experiment.json, OUT/report.md and plots, means with 95 % intervals over seeds.

    Ctrl-C (or SIGTERM) stops the running cells gracefully and keeps the finished ones (exit 130);
    the same command then resumes, skipping the complete cells."""
    from launcher.evaluation.experiment_report import main_table
    from launcher.experiment import ExperimentInterrupted, load_experiment, run_experiment

    signal.signal(signal.SIGTERM, _interrupt)
    # a Ctrl-C stops the cells gracefully even where a parent shell left SIGINT ignored (a script's `&`)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with input_errors_exit():
        plan = load_experiment(file, preset, scenario, seeds)
        try:
            show = progress and error_console.is_terminal
            results = run_experiment(plan, out, jobs, interval, error_console, show, startup_timeout_s)
        except ExperimentInterrupted as interrupted:
            error_console.print(f"[yellow]interrupted[/yellow]: {interrupted}; rerun the same command to resume")
            raise typer.Exit(130) from interrupted
    for line in main_table(results):
        console.print(line, markup=False, highlight=False)
    for warning in results["warnings"]:
        error_console.print(f"[yellow]warning:[/yellow] {warning}", highlight=False)
    if results["incomplete"]:
        error_console.print(
            f"[yellow]warning:[/yellow] {len(results['incomplete'])} cell(s) did not complete and are left out; "
            "rerun the same command to run them again"
        )
    console.print(f"results in {out}/experiment.json and {out}/report.md", markup=False, highlight=False)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _print_results(metrics: dict[str, Any], wide: bool = False) -> None:
    from launcher.evaluation.report import print_table

    print_table(metrics, console, wide)
    for warning in metrics.get("warnings", []):
        error_console.print(f"[yellow]warning:[/yellow] {warning}", highlight=False)
    console.print(f"results in {metrics['run_dir']}/metrics.json")


@app.command()
def host(
    connect: str = typer.Option(..., "--connect", help="The coordinator's router, its `run --listen` endpoint (e.g. tcp/10.0.0.1:7447)."),
    listen: str | None = typer.Option(
        None, "--listen", help="This host's router endpoint, where its agents connect (default: a free loopback port)."
    ),
    name: str | None = typer.Option(None, "--name", help="This host's name in the hosts file (default: the machine's host name)."),
    work_dir: Path = typer.Option(
        Path("host-runs"), "--work-dir", help="Where each run's scenario, configs and logs go (<dir>/<run id>/)."
    ),
    once: bool = typer.Option(False, "--once", help="Serve one run, then exit (default: serve runs until Ctrl-C)."),
) -> None:
    """Run the vehicles that coordinators (`launch-scenario run --hosts`) assign to this machine.

    Opens this host's Zenoh router, connected to the coordinator's, and serves runs one after
    another until Ctrl-C or SIGTERM (which stop the vehicles still running)."""
    import socket

    from launcher.host import HostDaemon
    from launcher.hosts import check_listen_endpoint
    from vehicle_agent.transport.session import free_tcp_port

    with input_errors_exit():
        check_listen_endpoint(connect, "--connect")
        endpoint = check_listen_endpoint(listen) if listen else f"tcp/127.0.0.1:{free_tcp_port()}"
        daemon = HostDaemon(name or socket.gethostname().split(".")[0], connect, endpoint, work_dir, once)
    raise typer.Exit(daemon.serve())


@app.command()
def score(
    run_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="A run directory (complete, interrupted or killed)."),
    iou_threshold: float | None = typer.Option(None, "--iou-threshold", help="BEV IoU to match with (default: the run's own)."),
    wide: bool = typer.Option(False, "--wide", help="Print every setting and column (node breakdown, packets, runtimes)."),
) -> None:
    """Score a run again from the records its collector stored: metrics.json, metrics.md and the plots are rewritten.

    Works on any run: one that completed, was interrupted, or whose launcher was killed; a vehicle
    without a final record is scored on the forecast records it sent and marked."""
    from launcher.scoring import IncompleteRun, rescore_run_dir

    with input_errors_exit():
        try:
            metrics = rescore_run_dir(run_dir, iou_threshold)
        except IncompleteRun as error:
            raise ValueError(str(error)) from error
    _print_results(metrics, wide)


@app.command()
def export(
    run_dir: Path = typer.Argument(
        ..., exists=True, file_okay=False, help="A run directory (its scenario, configs and collected records)."
    ),
    mcap: Path = typer.Option(..., "--mcap", dir_okay=False, help="MCAP file to write (.mcap), to open in Foxglove."),
    vehicle: list[str] = typer.Option([], "--vehicle", help="Export this vehicle (repeatable; default: every vehicle with records)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing MCAP file."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Export a run as an MCAP file for Foxglove: per vehicle the ground-truth boxes in its range, its own and its fused
    forecasts (with 2-sigma ellipses), the frame transforms, the packets it received, and the run's metrics."""
    from launcher.evaluation.mcap_export import export_mcap

    with input_errors_exit(), progress_bar_on_stderr("export", "{task.percentage:>3.0f}% {task.description}", progress) as bar:
        task = bar.add_task("starting", total=1.0)
        summary = export_mcap(
            run_dir, mcap, vehicle, overwrite, progress=lambda stage, done: bar.update(task, description=stage, completed=done)
        )
    total = sum(summary.messages.values())
    console.print(
        f"wrote {summary.path}: {total} messages on {len(summary.messages)} topics, {summary.size_bytes / 1e6:.1f} MB "
        f"in {summary.seconds:.1f} s ({', '.join(summary.vehicles)})",
        markup=False,
        highlight=False,
    )
    for topic, count in summary.messages.items():
        console.print(f"  {topic}: {count}", markup=False, highlight=False)
    for note in summary.notes:
        error_console.print(f"[yellow]note:[/yellow] {note}", highlight=False)


@app.command()
def view(
    run_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="A run directory."),
    vehicle: str | None = typer.Option(None, "--vehicle", help="The IV whose world is drawn (default: the run's first vehicle)."),
    out: Path | None = typer.Option(None, "--out", help="Animation to write, .mp4 or .gif (default: RUN_DIR/views/<vehicle>.mp4)."),
    frames: str | None = typer.Option(None, "--frames", help="Frames A:B of the vehicle's prediction ticks (slice bounds, e.g. 0:50)."),
    fps: int | None = typer.Option(None, "--fps", help="Frames per second (default: the vehicle's prediction rate: real time)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Animate one IV's bird's-eye world: road, true boxes, what it detected and what was occluded for
    it, its own and its fused forecasts (2-sigma ellipses), and the agents it knows only from shares."""
    from launcher.evaluation.scene_render import VIEWS_DIR, parse_frames, write_animation
    from launcher.evaluation.scene_view import VehicleView

    with input_errors_exit():
        scene = VehicleView(run_dir, vehicle)
        selected = parse_frames(frames, len(scene))
        rate_hz = fps if fps is not None else max(1, round(scene.config.prediction.rate_hz))
        if rate_hz < 1:
            raise ValueError(f"--fps must be positive, got {rate_hz}")
        path = out if out is not None else run_dir / VIEWS_DIR / f"{scene.vehicle_id}.mp4"
        with progress_bar_on_stderr("view", "{task.completed}/{task.total} frames", progress) as bar:
            task = bar.add_task("frames", total=len(selected))
            write_animation(scene, path, selected, rate_hz, progress=lambda done: bar.update(task, completed=done))
    console.print(f"{scene.vehicle_id}: {len(selected)} frames -> {path}")


@app.command()
def convert(
    spec: str = typer.Argument(..., help="Scenario spec to convert, e.g. av2:<log dir>, l5kit:<zarr dir> or ethucy:<file.txt>."),
    out: Path = typer.Argument(..., help="Unified scenario file to write (.npz); an existing file is never overwritten."),
    ivs: int | None = typer.Option(
        None, "--ivs", help="Number of virtual IVs K (the recording vehicle + K-1 vehicles near it); default 4."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of procedural sources (builtin:urban)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Convert a scenario (e.g. a real log) into one unified .npz file that `run --scenario file:OUT` replays."""
    from launcher.scenarios import convert_scenario

    with input_errors_exit(), progress_bar_on_stderr("convert", "{task.percentage:>3.0f}% {task.description}", progress) as bar:
        task = bar.add_task("starting", total=1.0)
        scenario = convert_scenario(
            spec, out, n_ivs=ivs, seed=seed, progress=lambda stage, done: bar.update(task, description=stage, completed=done)
        )
    _print_conversion_summary(scenario, out)


def _print_conversion_summary(scenario: Scenario, out: Path) -> None:
    """What was written, and per IV how much of its in-range ground truth a default run will miss to occlusion."""
    from vehicle_agent.config import PerceptionConfig
    from vehicle_agent.perception.occlusion_summary import iv_occlusion

    per_class = np.bincount(scenario.object_class, minlength=len(ObjectClass))
    counts = ", ".join(f"{int(n)} {cls.name.lower()}" for cls, n in zip(ObjectClass, per_class, strict=True) if n)
    console.print(
        f"wrote {out}: {scenario.name}, {scenario.n_frames} frames over {scenario.duration_s:.1f} s, "
        f"{scenario.n_objects} objects ({counts or 'none'})",
        markup=False,
        highlight=False,
    )
    if not scenario.iv_ids:
        console.print(
            "no IVs (nothing for `launch-scenario run`; the file is for predictor training and evaluation)", markup=False, highlight=False
        )
        return
    perception = PerceptionConfig()  # the agents' default perception
    range_m, threshold = perception.range_m, perception.occlusion_threshold
    for summary in iv_occlusion(scenario, range_m, perception.n_rays, threshold):
        console.print(
            f"IV {summary.object_id}: in {summary.n_frames} frames, {summary.n_in_range} boxes within {range_m:.0f} m, "
            f"{summary.occluded_fraction:.1%} occluded (score > {threshold})",
            markup=False,
            highlight=False,
        )
    console.print(f"run it with: launch-scenario run --scenario file:{out}", markup=False, highlight=False)


# --- learned predictors: training and evaluation -----------------------------------------------

predictor_cli.register(app)  # train-predictor, calibrate-kalman, evaluate-predictor


@app.command("list")
def list_scenarios() -> None:
    """Show the scenario sources that --scenario accepts."""
    for source in SOURCES.values():
        console.print(f"{source.summary}")


def entry_point() -> None:
    app()


if __name__ == "__main__":
    sys.exit(app())
