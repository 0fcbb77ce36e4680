"""`launch-scenario`: run a fleet on a scenario and score it; list the available scenarios; convert real data."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.console import Console

from launcher.scenarios import DEFAULT_SCENARIO, SOURCES
from vehicle_agent.config import RunMode
from vehicle_agent.scenario.model import ObjectClass, Scenario

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Launch a fleet of vehicle-agent processes on a scenario and evaluate it.")
# A pipe or CI log gets a wide fixed width, so the results table is not squeezed to 80 columns.
console = Console() if sys.stdout.isatty() else Console(width=160)
error_console = Console(stderr=True, soft_wrap=True)  # error messages hold paths: never break them across lines


def _progress_bar(label: str, count_format: str, progress: bool) -> Any:
    """launcher.run.progress_bar on stderr; only a terminal gets it (a pipe would keep its last
    frame as stray lines)."""
    from launcher.run import progress_bar

    return progress_bar(label, count_format, error_console, progress and error_console.is_terminal)


@contextlib.contextmanager
def _input_errors_exit() -> Iterator[None]:
    """Bad input ends a command with a clear message: exit 1 for a refused overwrite, 2 otherwise."""
    from rich.markup import escape

    try:
        yield
    except FileExistsError as error:
        error_console.print(f"[red]refused:[/red] {escape(str(error))}")
        raise typer.Exit(1) from error
    except (ValueError, FileNotFoundError) as error:
        error_console.print(f"[red]error:[/red] {escape(str(error))}")
        raise typer.Exit(2) from error


@app.command()
def run(
    scenario: str = typer.Option(DEFAULT_SCENARIO, "--scenario", help="Scenario spec, e.g. builtin:urban or file:scene.npz."),
    seed: int = typer.Option(0, "--seed", help="Run seed: drives the procedural scenario and every random draw."),
    mode: RunMode = typer.Option(RunMode.LOCKSTEP, "--mode", case_sensitive=False, help="lockstep (deterministic tick barrier) or realtime (wall clock)."),
    out: Path | None = typer.Option(None, "--out", help="Run directory (default: runs/<time>_<scenario>_seed<N>_<mode>)."),
    fleet: Path | None = typer.Option(None, "--fleet", exists=True, dir_okay=False, help="Fleet file (TOML) with per-vehicle settings."),
    fusion: str | None = typer.Option(
        None, "--fusion", help="Fuser of every vehicle: gp (the default), gp-exact, ivw or none; off: no collaboration layer (individual forecasts only)."
    ),
    netem: str | None = typer.Option(
        None, "--netem",
        help="V2V channel for every vehicle: none, paper-delay, paper-delay-drop or a profile file (TOML). "
        "Several, comma-separated (e.g. none,paper-delay,paper-delay-drop), run once each and merge into one table (paper Table 6).",
    ),
    iou_threshold: float = typer.Option(0.5, "--iou-threshold", help="BEV IoU needed to match a forecast box to a ground-truth box."),
    startup_timeout_s: float = typer.Option(30.0, "--startup-timeout", help="Seconds every process gets to come up."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Run one scenario with one OS process per intelligent vehicle, then print its results table."""
    from launcher.evaluation.evaluate import EvaluationConfig
    from launcher.evaluation.report import print_table
    from launcher.run import RunFailure, RunOptions, run_netem_comparison, run_scenario

    with _input_errors_exit():
        try:
            options = RunOptions(
                scenario=scenario, seed=seed, mode=mode, out_dir=out, fleet_path=fleet, fusion_method=fusion,
                startup_timeout_s=startup_timeout_s, evaluation=EvaluationConfig(iou_threshold=iou_threshold), show_progress=progress,
            )
            profiles = [name.strip() for name in netem.split(",")] if netem else []
            if any(not name for name in profiles):
                raise ValueError(f"--netem {netem!r}: empty profile name in the list")
            if len(profiles) > 1:
                metrics = run_netem_comparison(options, profiles, error_console)
            else:
                metrics = run_scenario(dataclasses.replace(options, netem_profile=profiles[0] if profiles else None), error_console)
        except RunFailure as error:
            error_console.print(f"[red]run failed:[/red] {error}")
            raise typer.Exit(1) from error
    print_table(metrics, console)
    console.print(f"results in {metrics['run_dir']}/metrics.json")


@app.command()
def convert(
    spec: str = typer.Argument(..., help="Scenario spec to convert, e.g. av2:<log dir>, l5kit:<zarr dir> or ethucy:<file.txt>."),
    out: Path = typer.Argument(..., help="Unified scenario file to write (.npz); an existing file is never overwritten."),
    ivs: int | None = typer.Option(None, "--ivs", help="Number of virtual IVs K (the recording vehicle + K-1 vehicles near it); default 4."),
    seed: int = typer.Option(0, "--seed", help="Seed of procedural sources (builtin:urban)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Convert a scenario (e.g. a real log) into one unified .npz file that `run --scenario file:OUT` replays."""
    from launcher.scenarios import convert_scenario

    with _input_errors_exit(), _progress_bar("convert", "{task.percentage:>3.0f}% {task.description}", progress) as bar:
        task = bar.add_task("starting", total=1.0)
        scenario = convert_scenario(
            spec, out, n_ivs=ivs, seed=seed, progress=lambda stage, done: bar.update(task, description=stage, completed=done)
        )
    _print_conversion_summary(scenario, out)


def _print_conversion_summary(scenario: Scenario, out: Path) -> None:
    """What was written, and per IV how much of its in-range ground truth a default run will miss to occlusion."""
    from vehicle_agent.config import AgentConfig
    from vehicle_agent.scenario.virtual_ivs import iv_occlusion

    per_class = np.bincount(scenario.object_class, minlength=len(ObjectClass))
    counts = ", ".join(f"{int(n)} {cls.name.lower()}" for cls, n in zip(ObjectClass, per_class, strict=True) if n)
    plain = {"markup": False, "highlight": False}  # paths and names are data, not rich markup
    console.print(
        f"wrote {out}: {scenario.name}, {scenario.n_frames} frames over {scenario.duration_s:.1f} s, "
        f"{scenario.n_objects} objects ({counts or 'none'})",
        **plain,
    )
    if not scenario.iv_ids:
        console.print("no IVs (nothing for `launch-scenario run`; the file is for predictor training and evaluation)", **plain)
        return
    defaults = {f.name: f.default for f in dataclasses.fields(AgentConfig)}  # the agents' default perception
    range_m, threshold = defaults["perception_range_m"], defaults["occlusion_threshold"]
    for summary in iv_occlusion(scenario, range_m, defaults["n_rays"], threshold):
        console.print(
            f"IV {summary.object_id}: in {summary.n_frames} frames, {summary.n_in_range} boxes within {range_m:.0f} m, "
            f"{summary.occluded_fraction:.1%} occluded (score > {threshold})",
            **plain,
        )
    console.print(f"run it with: launch-scenario run --scenario file:{out}", **plain)


# --- learned predictors: training and evaluation -----------------------------------------------

# The real excerpts live beside the repository (never in it); paths are relative to the working
# directory, which for these commands is the repository root.
DATASETS_DIR = Path("../shared/datasets")
AV2_LOG = "av2/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
L5_SCENE = "lyft_l5kit_single_scene"
# Real vehicles for training: an Austin motion-forecasting scenario (the held-out AV2 log is Pittsburgh).
AV2_FORECASTING = "av2/forecasting_scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151"
# ETH/UCY split: five files train, three are held out for evaluation (pedestrians on unseen scenes).
ETH_UCY_TRAIN = ("biwi_eth", "crowds_zara01", "crowds_zara03", "students001", "uni_examples")
ETH_UCY_HELD_OUT = ("biwi_hotel", "crowds_zara02", "students003")
DEFAULT_TRAIN_SEEDS = "1-8"
DEFAULT_EVAL_SEEDS = "100"  # built-in scenes for evaluation: seeds never used in training


def default_training_specs(datasets_dir: Path) -> list[str]:
    """The shipped LSTM's data: procedural scenes, the Lyft L5 scene, five ETH/UCY files and the AV2 forecasting scenario."""
    return [
        "builtin:urban", f"l5kit:{datasets_dir / L5_SCENE}", *(f"ethucy:{datasets_dir / 'eth_ucy' / name}.txt" for name in ETH_UCY_TRAIN),
        f"av2-forecasting:{datasets_dir / AV2_FORECASTING}",
    ]


def default_evaluation_specs(datasets_dir: Path) -> list[str]:
    """Real data none of the shipped checkpoints saw: the AV2 sensor log and three ETH/UCY files."""
    return [f"av2:{datasets_dir / AV2_LOG}", *(f"ethucy:{datasets_dir / 'eth_ucy' / name}.txt" for name in ETH_UCY_HELD_OUT)]


def parse_seeds(text: str) -> list[int]:
    """'1-8' or '1,3,5' (or a mix, '1-3,7') -> seeds."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            first, sep, last = part.strip().partition("-")
            seeds.extend(range(int(first), int(last) + 1) if sep else [int(first)])
    except ValueError:
        raise ValueError(f"--seeds must read like 1-8 or 1,3,5; got {text!r}") from None
    if not seeds:
        raise ValueError(f"--seeds names no seed: {text!r}")
    return seeds


def _require_real_data(specs: list[str], specs_given: bool, datasets_dir: Path, alternative: str) -> None:
    """FileNotFoundError naming the real-data excerpts among `specs` that are not on this machine."""
    missing = _missing_real_data(specs)
    if missing:
        hint = f" (expected under {datasets_dir}, relative to {Path.cwd()}); pass --datasets-dir, or {alternative}, e.g. --data builtin:urban"
        raise FileNotFoundError("the real-data excerpts are not on this machine: " + ", ".join(missing) + ("" if specs_given else hint))


def _missing_real_data(specs: list[str]) -> list[str]:
    """The paths of real-data specs that are not on this machine."""
    from launcher.scenarios import split_spec

    missing = []
    for spec in specs:
        source, argument, _ = split_spec(spec)
        if source.scheme not in ("builtin",) and not Path(argument).exists():
            missing.append(argument)
    return missing


def _spec_runs(specs: list[str], seeds: list[int]) -> list[tuple[str, str, int]]:
    """(label, spec, seed) to load: a seeded built-in spec once per seed, any other spec once."""
    runs = []
    for spec in specs:
        if spec.startswith("builtin:"):
            runs.extend((f"{spec}#seed={seed}", spec, seed) for seed in seeds)
        else:
            runs.append((spec, spec, 0))
    return runs


def _spec_key(label: str) -> str:
    """A label with its path made absolute, to tell whether two labels name the same data."""
    scheme, _, rest = label.partition(":")
    if scheme == "builtin":
        return label
    path, sep, options = rest.partition("?")
    return f"{scheme}:{Path(path).resolve()}{sep}{options}"


def _load_windows(runs: list[tuple[str, str, int]], step_s: float, history_steps: int, horizon_steps: int, stride_steps: int, show: bool) -> list[tuple[str, Any]]:
    """(label, windows) per loaded scenario, with a progress bar."""
    from launcher.scenarios import resolve_scenario
    from vehicle_agent.prediction.windows import build_windows, resample_scenario

    loaded = []
    with _progress_bar("data", "{task.completed}/{task.total} {task.description}", show) as bar:
        task = bar.add_task("", total=len(runs))
        for label, spec, seed in runs:
            bar.update(task, description=label[-60:])
            scenario = resolve_scenario(spec, seed)
            windows = build_windows(resample_scenario(scenario, step_s, source=label), history_steps, horizon_steps, stride_steps)
            loaded.append((label, windows))
            bar.advance(task)
    return loaded


@app.command("train-predictor")
def train_predictor_command(
    kind: str = typer.Option("lstm", "--kind", help="Model: lstm or transformer."),
    out: Path = typer.Option(..., "--out", dir_okay=False, help="Checkpoint file to write (.pt)."),
    data: list[str] | None = typer.Option(None, "--data", help="Scenario spec to train on (repeatable); default: builtin:urban, the Lyft L5 scene, five ETH/UCY files and the AV2 forecasting scenario."),
    seeds: str = typer.Option(DEFAULT_TRAIN_SEEDS, "--seeds", help="Seeds of the built-in procedural specs, e.g. 1-8 or 1,3,5."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    history_s: float = typer.Option(1.0, "--history-s", help="History fed to the model (paper '12': 1 s, '23': 2 s)."),
    horizon_s: float = typer.Option(2.0, "--horizon-s", help="Forecast horizon (paper '12': 2 s, '23': 3 s)."),
    step_s: float = typer.Option(0.1, "--step-s", help="Model time step; data is resampled onto it."),
    hidden_size: int = typer.Option(64, "--hidden-size", help="LSTM hidden size / Transformer model width."),
    num_layers: int = typer.Option(1, "--layers", help="LSTM or Transformer layers."),
    num_heads: int = typer.Option(4, "--heads", help="Transformer attention heads."),
    feedforward_size: int = typer.Option(128, "--feedforward-size", help="Transformer feed-forward width."),
    kinematic_skip: str = typer.Option("kf", "--kinematic-skip", help="The mean corrects this continuation of the history: tracker (the tracker's CA Kalman rollout, the baseline's mean), kf (a CA filter run again over the filtered history), cv, ca (least-squares fit) or none."),
    correction_ramp: bool = typer.Option(True, "--correction-ramp/--no-correction-ramp", help="Scale the network's mean correction at step k by (k/F)^power."),
    correction_ramp_power: float = typer.Option(1.0, "--correction-ramp-power", help="Power of the correction ramp (above 1: later onset)."),
    filter_history: bool = typer.Option(True, "--filter-history/--raw-history", help="Train on the tracker's filtered positions (as the agent sees them) or on the raw annotations."),
    nll_target: str = typer.Option("integrated", "--nll-target", help="NLL on integrated positions or on each step's displacement: integrated or steps."),
    beta_nll: float = typer.Option(0.5, "--beta-nll", help="beta-NLL weighting in [0, 1] (0: the plain Gaussian NLL)."),
    epsilon_m: float = typer.Option(0.01, "--epsilon-m", help="FGSM step on the history positions, metres (0: no adversarial term)."),
    adversarial_weight: float = typer.Option(1.0, "--adversarial-weight", help="Weight of the adversarial NLL in the loss."),
    truncate_probability: float = typer.Option(0.3, "--truncate-probability", help="Share of training histories cut short each epoch."),
    wander_amplitude_m: float = typer.Option(0.0, "--wander-amplitude-m", help="Largest slow wander added to synthetic (builtin:) tracks each epoch, metres (0: none)."),
    wander_probability: float = typer.Option(0.5, "--wander-probability", help="Share of synthetic windows that wander each epoch."),
    learning_rate: float = typer.Option(1e-3, "--learning-rate", help="Adam learning rate (cosine decay over --epochs)."),
    batch_size: int = typer.Option(256, "--batch-size"),
    max_epochs: int = typer.Option(30, "--epochs", help="Most epochs to run."),
    patience_epochs: int = typer.Option(5, "--patience", help="Stop after this many epochs without a better validation NLL."),
    validation_fraction: float = typer.Option(0.15, "--validation-fraction", help="Share of objects held out for early stopping."),
    stride_steps: int = typer.Option(2, "--stride-steps", help="Cut a window every this many steps."),
    seed: int = typer.Option(0, "--seed", help="Training seed (weights, split, truncation, batch order)."),
    threads: int = typer.Option(2, "--threads", help="CPU threads for training (recorded: results are reproducible per thread count)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Train an LSTM or Transformer predictor (Gaussian NLL + FGSM term, early stopping) and write its checkpoint."""
    from vehicle_agent.prediction.training import TrainingRecipe

    with _input_errors_exit():
        recipe = TrainingRecipe(
            kind=kind, history_s=history_s, horizon_s=horizon_s, step_s=step_s, hidden_size=hidden_size, num_layers=num_layers,
            num_heads=num_heads, feedforward_size=feedforward_size, kinematic_skip=kinematic_skip, correction_ramp=correction_ramp,
            correction_ramp_power=correction_ramp_power,
            filter_history=filter_history, nll_target=nll_target,
            beta_nll=beta_nll, epsilon_m=epsilon_m, adversarial_weight=adversarial_weight, truncate_probability=truncate_probability,
            wander_amplitude_m=wander_amplitude_m, wander_probability=wander_probability,
            learning_rate=learning_rate, batch_size=batch_size, max_epochs=max_epochs, patience_epochs=patience_epochs,
            validation_fraction=validation_fraction, stride_steps=stride_steps, seed=seed, threads=threads,
        )
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out} already exists; choose another --out or pass --overwrite")
        specs = list(data) if data else default_training_specs(datasets_dir)
        _require_real_data(specs, bool(data), datasets_dir, "--data specs to train on other data")
        runs = _spec_runs(specs, parse_seeds(seeds))
        loaded = _load_windows(runs, recipe.step_s, recipe.history_steps, recipe.horizon_steps, recipe.stride_steps, progress)
    checkpoint = _train_with_progress(recipe, loaded, runs, progress)
    checkpoint.training["command"] = "launch-scenario " + " ".join(sys.argv[1:])
    from vehicle_agent.prediction.checkpoint import save_checkpoint

    save_checkpoint(out, checkpoint, overwrite=overwrite)
    info = checkpoint.training
    plain = {"markup": False, "highlight": False}
    console.print(
        f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB): {recipe.kind}, {info['windows']['train']} training / "
        f"{info['windows']['validation']} validation windows, best validation NLL {info['best_validation_nll']:.3f} at epoch "
        f"{info['best_epoch']} of {info['epochs_run']}, {info['training_time_s']:.0f} s",
        **plain,
    )


def _train_with_progress(recipe: Any, loaded: list[tuple[str, Any]], runs: list[tuple[str, str, int]], show: bool) -> Any:
    from vehicle_agent.prediction.training import EpochReport, train_predictor
    from vehicle_agent.prediction.windows import Windows

    windows = Windows.concat([w for _, w in loaded])
    counts = {label: len(w) for label, w in loaded}
    data_specs = {"specs": [label for label, _, _ in runs], "windows_per_spec": counts, "resampled_to_step_s": recipe.step_s}
    with _progress_bar("train {task.fields[epoch]}", "{task.description}", show) as bar:
        task = bar.add_task("", total=None, epoch="")

        def report(epoch: int, batch: int, n_batches: int, done: EpochReport | None) -> None:
            bar.update(task, completed=batch, total=n_batches, epoch=f"epoch {epoch}/{recipe.max_epochs}")
            if done is not None:
                mark = "*" if done.improved else " "
                error_console.print(
                    f"epoch {done.epoch:3d}  loss {done.train_loss:8.3f}  validation NLL {done.val_nll:8.3f}{mark}  FDE {done.val_fde_m:.3f} m",
                    markup=False, highlight=False,
                )

        return train_predictor(windows, recipe, data_specs, report)


@app.command("calibrate-kalman")
def calibrate_kalman_command(
    out: Path = typer.Option(Path("vehicle_agent/prediction/checkpoints/kalman_calibration.json"), "--out", dir_okay=False, help="Calibration file to write."),
    data: list[str] | None = typer.Option(None, "--data", help="Scenario spec to fit on (repeatable); default: the learned predictors' training data."),
    seeds: str = typer.Option(DEFAULT_TRAIN_SEEDS, "--seeds", help="Seeds of the built-in procedural specs."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    horizon_s: float = typer.Option(3.0, "--horizon-s", help="Longest horizon the scale table covers (longer ones hold its last value)."),
    step_s: float = typer.Option(0.1, "--step-s", help="Forecast step of the fit."),
    history_steps: int = typer.Option(10, "--history-steps", help="Track ages fitted: the filter sees the last 1..N positions before each forecast."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Fit the Kalman predictor's variance scales (per horizon step, class group and track age) on training data."""
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import score_predictor
    from vehicle_agent.prediction.kalman_calibration import fit_calibration
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor

    tracker = TrackerConfig()  # the agents' default tracker, as evaluate-predictor uses
    with _input_errors_exit():
        if not horizon_s > 0 or not step_s > 0 or history_steps < 1:
            raise ValueError(f"--horizon-s, --step-s and --history-steps must be positive, got {horizon_s}, {step_s}, {history_steps}")
        horizon_steps = int(round(horizon_s / step_s))
        specs = list(data) if data else default_training_specs(datasets_dir)
        _require_real_data(specs, bool(data), datasets_dir, "--data specs")
        runs = _spec_runs(specs, parse_seeds(seeds))
        loaded = _load_windows(runs, step_s, history_steps, horizon_steps, 1, progress)
    raw = KalmanPredictor(tracker.accel_noise_std_mps2)
    m2, classes = [], []
    for _, windows in loaded:
        if len(windows):
            # every window once per track age: filtered from its last 1..history_steps positions
            m2.append(np.stack([score_predictor(raw, windows.last_history(age), step_s, tracker)[1] for age in range(1, history_steps + 1)]))
            classes.append(np.asarray(windows.object_class))
    if not m2:
        error_console.print("[red]error:[/red] no data set gave a window to fit on")
        raise typer.Exit(2)
    meta = {"data": [label for label, _, _ in runs], "tracker": dataclasses.asdict(tracker), "history_steps": history_steps,
            "command": "launch-scenario " + " ".join(sys.argv[1:])}
    calibration = fit_calibration(np.concatenate(m2, axis=1), np.concatenate(classes), step_s, meta)
    out.parent.mkdir(parents=True, exist_ok=True)
    calibration.save(out)
    shown = [t for t in (0.5, 1.0, 2.0, 3.0) if t <= horizon_s + 1e-9]
    for group, table in calibration.scales.items():
        for age in sorted({1, 2, history_steps}):
            cells = ", ".join(f"{t:g} s {float(np.interp(t, calibration.times_s, table[age - 1])):.4f}" for t in shown)
            console.print(f"{group}, {age} detections: variance scale {cells}", markup=False, highlight=False)
    console.print(f"calibration of {calibration.meta['windows']} windows in {out}", markup=False, highlight=False)


@app.command("evaluate-predictor")
def evaluate_predictor_command(
    data: list[str] | None = typer.Option(None, "--data", help="Scenario spec to evaluate on (repeatable); default: the held-out real data (AV2 log, three ETH/UCY files)."),
    checkpoint: list[Path] | None = typer.Option(None, "--checkpoint", help="Learned predictor checkpoint (repeatable); default: the shipped LSTM and Transformer."),
    seeds: str = typer.Option(DEFAULT_EVAL_SEEDS, "--seeds", help="Seeds of the built-in procedural specs."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    stride_steps: int = typer.Option(1, "--stride-steps", help="Cut a window every this many steps."),
    moving_speed_mps: float = typer.Option(0.5, "--moving-speed", help="Windows at least this fast also get a 'moving' row."),
    json_out: Path | None = typer.Option(None, "--json", dir_okay=False, help="Also write the scores (per horizon step) to this JSON file."),
    kalman_calibration: Path | None = typer.Option(None, "--kalman-calibration", dir_okay=False, help="Calibration of the 'kf' row (default: the shipped one); 'kf (uncalibrated)' is the raw filter."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """ADE/FDE and calibration (1/2-sigma coverage) of the learned predictors against the Kalman baseline, with and without its variance calibration."""
    import json

    from rich.markup import escape

    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.checkpoint import load_checkpoint, shipped_checkpoint
    from vehicle_agent.prediction.evaluation import ScoredWindows, score_predictors
    from vehicle_agent.prediction.kalman_calibration import load_calibration
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor
    from vehicle_agent.prediction.learned import LearnedPredictor

    tracker = TrackerConfig()  # the agents' default tracker: the filter every predictor reads
    with _input_errors_exit():
        paths = list(checkpoint) if checkpoint else [shipped_checkpoint("lstm"), shipped_checkpoint("transformer")]
        checkpoints = [(path, load_checkpoint(path)) for path in paths]
        shapes = {(c.config.step_s, c.config.history_steps, c.config.horizon_steps) for _, c in checkpoints}
        if len(shapes) > 1:
            raise ValueError(f"the checkpoints differ in (step_s, history steps, horizon steps): {sorted(shapes)}; evaluate them separately")
        step_s, history_steps, horizon_steps = shapes.pop()
        specs = list(data) if data else default_evaluation_specs(datasets_dir)
        _require_real_data(specs, bool(data), datasets_dir, "--data specs")
        runs = _spec_runs(specs, parse_seeds(seeds))
        loaded = _load_windows(runs, step_s, history_steps, horizon_steps, stride_steps, progress)

    calibration = load_calibration(str(kalman_calibration) if kalman_calibration else "shipped")
    predictors: dict[str, Any] = {
        "kf (uncalibrated)": KalmanPredictor(tracker.accel_noise_std_mps2),
        "kf": KalmanPredictor(tracker.accel_noise_std_mps2, calibration),
    }
    for path, ckpt in checkpoints:
        predictors[f"{ckpt.config.kind} ({path.name})"] = LearnedPredictor(ckpt.network(path), ckpt.config, frame_period_s=step_s)
        seen = {_spec_key(label) for label in ckpt.training.get("data", {}).get("specs", [])}
        for label, _ in loaded:
            if _spec_key(label) in seen:
                error_console.print(f"[yellow]warning:[/yellow] {escape(label)} is in the training data of {escape(str(path))}: not a held-out evaluation")
    scored = [(label, score_predictors(predictors, windows, step_s, tracker)) for label, windows in loaded if len(windows)]
    for label, windows in loaded:
        if not len(windows):
            error_console.print(f"[yellow]note:[/yellow] {escape(label)} has no window of {history_steps} + {horizon_steps} steps; skipped")
    if not scored:
        error_console.print("[red]error:[/red] no data set gave a window to evaluate")
        raise typer.Exit(2)
    if len(scored) > 1:
        scored.append(("all of the above", ScoredWindows.concat([s for _, s in scored])))
    _print_predictor_tables(scored, list(predictors), step_s, horizon_steps, moving_speed_mps)
    if json_out is not None:
        results = {
            label: {name: {"all": s.subset(name, step_s).to_json(), "moving": s.subset(name, step_s, moving_speed_mps).to_json()} for name in predictors}
            for label, s in scored
        }
        meta = {"step_s": step_s, "history_steps": history_steps, "horizon_steps": horizon_steps, "moving_speed_mps": moving_speed_mps,
                "checkpoints": [str(p) for p in paths], "tracker": dataclasses.asdict(tracker), "data": [label for label, _, _ in runs]}
        json_out.write_text(json.dumps({"meta": meta, "results": results}, indent=2, default=str) + "\n")
        console.print(f"scores in {json_out}", markup=False, highlight=False)


def _short_label(label: str) -> str:
    """'ethucy:../shared/datasets/eth_ucy/biwi_hotel.txt' -> 'ethucy:biwi_hotel.txt' (tables stay narrow)."""
    scheme, sep, rest = label.partition(":")
    if not sep or scheme == "builtin":
        return label
    path, _, options = rest.partition("?")
    name = Path(path).name
    name = name if len(name) <= 24 else name[:23] + "…"
    return f"{scheme}:{name}" + (f"?{options}" if options else "")


def _print_predictor_tables(scored: list[tuple[str, Any]], names: list[str], step_s: float, horizon_steps: int, moving_speed_mps: float) -> None:
    from rich.table import Table

    from vehicle_agent.prediction.evaluation import EXPECTED_IN_1_SIGMA, EXPECTED_IN_2_SIGMA

    horizon_s = horizon_steps * step_s
    summary = Table(
        title=f"Predictors at the {horizon_s:.1f} s horizon (step {step_s} s); calibrated: {EXPECTED_IN_1_SIGMA:.1%} in 1 sigma, {EXPECTED_IN_2_SIGMA:.1%} in 2 sigma",
    )
    for header in ("Data", "Subset", "Predictor", "Windows", "ADE m", f"FDE@{horizon_s:.0f}s m", f"1σ@{horizon_s:.0f}s", f"2σ@{horizon_s:.0f}s", "1σ all steps", "2σ all steps"):
        summary.add_column(header, justify="left" if header in ("Data", "Subset", "Predictor") else "right")
    times_s = [t for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0) if t <= horizon_s + 1e-9]
    per_step = Table(title="Per horizon step (all windows): displacement error m / share in 1 sigma / share in 2 sigma")
    for header in ("Data", "Predictor", *(f"{t:.1f} s" for t in times_s)):
        per_step.add_column(header, justify="left" if header in ("Data", "Predictor") else "right")
    for n, (label, scores) in enumerate(scored):
        short = _short_label(label)
        for subset, min_speed in (("all", None), (f"≥{moving_speed_mps:g} m/s", moving_speed_mps)):
            for name in names:
                s = scores.subset(name, step_s, min_speed)
                if s.n_windows == 0:
                    continue
                summary.add_row(
                    short, subset, name, str(s.n_windows), f"{s.ade_m:.3f}", f"{s.fde_m:.3f}", f"{s.in_1_sigma[-1]:.1%}", f"{s.in_2_sigma[-1]:.1%}",
                    f"{s.in_1_sigma.mean():.1%}", f"{s.in_2_sigma.mean():.1%}",
                )
        for name in names:
            s = scores.subset(name, step_s)
            cells = [f"{s.error_m[k]:.3f} / {s.in_1_sigma[k]:.0%} / {s.in_2_sigma[k]:.0%}" for k in (s.at_s(t) for t in times_s)]
            per_step.add_row(short, name, *cells)
        if n < len(scored) - 1:
            summary.add_section()
            per_step.add_section()
    console.print(summary)
    console.print(per_step)


@app.command("list")
def list_scenarios() -> None:
    """Show the scenario sources that --scenario accepts."""
    for source in SOURCES.values():
        console.print(f"{source.summary}")


def entry_point() -> None:
    app()


if __name__ == "__main__":
    sys.exit(app())
