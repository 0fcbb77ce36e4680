"""The predictor commands of `launch-scenario`: train-predictor, calibrate-kalman and
evaluate-predictor, with the data they load (procedural seeds and the real excerpts)."""

from __future__ import annotations

import dataclasses
import enum
import functools
import inspect
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import typer

from launcher.cli_support import console, error_console, input_errors_exit, progress_bar_on_stderr
from vehicle_agent.prediction.recipe import TrainingRecipe


def register(app: typer.Typer) -> None:
    """Add the predictor commands to the `launch-scenario` app."""
    app.command("train-predictor")(with_recipe_options(train_predictor_command))
    app.command("calibrate-kalman")(calibrate_kalman_command)
    app.command("evaluate-predictor")(evaluate_predictor_command)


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
        "builtin:urban",
        f"l5kit:{datasets_dir / L5_SCENE}",
        *(f"ethucy:{datasets_dir / 'eth_ucy' / name}.txt" for name in ETH_UCY_TRAIN),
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
        hint = (
            f" (expected under {datasets_dir}, relative to {Path.cwd()}); pass --datasets-dir, or {alternative}, e.g. --data builtin:urban"
        )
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
    runs: list[tuple[str, str, int]] = []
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


def _load_windows(
    runs: list[tuple[str, str, int]], step_s: float, history_steps: int, horizon_steps: int, stride_steps: int, show: bool
) -> list[tuple[str, Any]]:
    """(label, windows) per loaded scenario, with a progress bar."""
    from launcher.scenarios import resolve_scenario
    from vehicle_agent.prediction.windows import build_windows, resample_scenario

    loaded = []
    with progress_bar_on_stderr("data", "{task.completed}/{task.total} {task.description}", show) as bar:
        task = bar.add_task("", total=len(runs))
        for label, spec, seed in runs:
            bar.update(task, description=label[-60:])
            scenario = resolve_scenario(spec, seed)
            windows = build_windows(resample_scenario(scenario, step_s, source=label), history_steps, horizon_steps, stride_steps)
            loaded.append((label, windows))
            bar.advance(task)
    return loaded


def train_predictor_command(
    out: Path = typer.Option(..., "--out", dir_okay=False, help="Checkpoint file to write (.pt)."),
    data: list[str] | None = typer.Option(
        None,
        "--data",
        help=(
            "Scenario spec to train on (repeatable); default: builtin:urban, the Lyft L5 scene, five ETH/UCY files and the AV2 "
            "forecasting scenario."
        ),
    ),
    seeds: str = typer.Option(DEFAULT_TRAIN_SEEDS, "--seeds", help="Seeds of the built-in procedural specs, e.g. 1-8 or 1,3,5."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
    **recipe_fields: Any,  # one option per TrainingRecipe field (with_recipe_options)
) -> None:
    """Train an LSTM or Transformer predictor (Gaussian NLL + FGSM term, early stopping) and write its checkpoint."""
    with input_errors_exit():
        recipe = TrainingRecipe(**recipe_fields)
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
    console.print(
        f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB): {recipe.kind}, {info['windows']['train']} training / "
        f"{info['windows']['validation']} validation windows, best validation NLL {info['best_validation_nll']:.3f} at epoch "
        f"{info['best_epoch']} of {info['epochs_run']}, {info['training_time_s']:.0f} s",
        markup=False,
        highlight=False,
    )


def _choice_type(name: str, values: tuple[str, ...]) -> Any:
    """An enum of `values`: typer lists an enum option's values as its choices and refuses others."""
    return enum.StrEnum(name, [(value, value) for value in values])


def with_recipe_options(command: Callable[..., None]) -> Callable[..., None]:
    """`command` with its **recipe_fields spelled out for typer: one option per TrainingRecipe field,
    its flag, default and help from the field (vehicle_agent.prediction.recipe.option)."""
    hints = typing.get_type_hints(command)
    params = [
        p.replace(annotation=hints.get(p.name, p.annotation))
        for p in inspect.signature(command).parameters.values()
        if p.kind is not p.VAR_KEYWORD
    ]
    recipe_hints = typing.get_type_hints(TrainingRecipe)
    for field in dataclasses.fields(TrainingRecipe):
        annotation: Any = recipe_hints[field.name]
        default = field.default
        if field.metadata["choices"]:  # an enum of the field's values, so --help lists them and typer checks them
            annotation = _choice_type(f"{field.name}_choice", field.metadata["choices"])
            default = annotation(field.default)
        option = typer.Option(default, field.metadata["flag"], help=field.metadata["help"])
        params.append(inspect.Parameter(field.name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation))

    @functools.wraps(command)
    def spelled_out(**options: Any) -> None:
        command(**{name: value.value if isinstance(value, enum.Enum) else value for name, value in options.items()})

    spelled_out.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    spelled_out.__annotations__ = {p.name: p.annotation for p in params}
    return spelled_out


def _train_with_progress(recipe: Any, loaded: list[tuple[str, Any]], runs: list[tuple[str, str, int]], show: bool) -> Any:
    from vehicle_agent.prediction.training import EpochReport, train_predictor
    from vehicle_agent.prediction.windows import Windows

    windows = Windows.concat([w for _, w in loaded])
    counts = {label: len(w) for label, w in loaded}
    data_specs = {"specs": [label for label, _, _ in runs], "windows_per_spec": counts, "resampled_to_step_s": recipe.step_s}
    with progress_bar_on_stderr("train {task.fields[epoch]}", "{task.description}", show) as bar:
        task = bar.add_task("", total=None, epoch="")

        def report(epoch: int, batch: int, n_batches: int, done: EpochReport | None) -> None:
            bar.update(task, completed=batch, total=n_batches, epoch=f"epoch {epoch}/{recipe.max_epochs}")
            if done is not None:
                mark = "*" if done.improved else " "
                error_console.print(
                    f"epoch {done.epoch:3d}  loss {done.train_loss:8.3f}  validation NLL {done.val_nll:8.3f}{mark}  FDE "
                    f"{done.val_fde_m:.3f} m",
                    markup=False,
                    highlight=False,
                )

        return train_predictor(windows, recipe, data_specs, report)


def calibrate_kalman_command(
    out: Path = typer.Option(
        Path("vehicle_agent/prediction/checkpoints/kalman_calibration.json"), "--out", dir_okay=False, help="Calibration file to write."
    ),
    data: list[str] | None = typer.Option(
        None, "--data", help="Scenario spec to fit on (repeatable); default: the learned predictors' training data."
    ),
    seeds: str = typer.Option(DEFAULT_TRAIN_SEEDS, "--seeds", help="Seeds of the built-in procedural specs."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    horizon_s: float = typer.Option(3.0, "--horizon-s", help="Longest horizon the scale table covers (longer ones hold its last value)."),
    step_s: float = typer.Option(0.1, "--step-s", help="Forecast step of the fit."),
    history_steps: int = typer.Option(
        10, "--history-steps", help="Track ages fitted: the filter sees the last 1..N positions before each forecast."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Fit the Kalman predictor's variance scales (per horizon step, class group and track age) on training data."""
    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.evaluation import score_predictor
    from vehicle_agent.prediction.kalman_calibration import fit_calibration
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor

    tracker = TrackerConfig()  # the agents' default tracker, as evaluate-predictor uses
    with input_errors_exit():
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
            m2.append(
                np.stack([score_predictor(raw, windows.last_history(age), step_s, tracker)[1] for age in range(1, history_steps + 1)])
            )
            classes.append(np.asarray(windows.object_class))
    if not m2:
        error_console.print("[red]error:[/red] no data set gave a window to fit on")
        raise typer.Exit(2)
    meta = {
        "data": [label for label, _, _ in runs],
        "tracker": dataclasses.asdict(tracker),
        "history_steps": history_steps,
        "command": "launch-scenario " + " ".join(sys.argv[1:]),
    }
    calibration = fit_calibration(np.concatenate(m2, axis=1), np.concatenate(classes), step_s, meta)
    out.parent.mkdir(parents=True, exist_ok=True)
    calibration.save(out)
    shown = [t for t in (0.5, 1.0, 2.0, 3.0) if t <= horizon_s + 1e-9]
    for group, table in calibration.scales.items():
        for age in sorted({1, 2, history_steps}):
            cells = ", ".join(f"{t:g} s {float(np.interp(t, calibration.times_s, table[age - 1])):.4f}" for t in shown)
            console.print(f"{group}, {age} detections: variance scale {cells}", markup=False, highlight=False)
    console.print(f"calibration of {calibration.meta['windows']} windows in {out}", markup=False, highlight=False)


def evaluate_predictor_command(
    data: list[str] | None = typer.Option(
        None, "--data", help="Scenario spec to evaluate on (repeatable); default: the held-out real data (AV2 log, three ETH/UCY files)."
    ),
    checkpoint: list[Path] | None = typer.Option(
        None, "--checkpoint", help="Learned predictor checkpoint (repeatable); default: the shipped LSTM and Transformer."
    ),
    seeds: str = typer.Option(DEFAULT_EVAL_SEEDS, "--seeds", help="Seeds of the built-in procedural specs."),
    datasets_dir: Path = typer.Option(DATASETS_DIR, "--datasets-dir", help="Where the real excerpts are (for the default --data)."),
    stride_steps: int = typer.Option(1, "--stride-steps", help="Cut a window every this many steps."),
    moving_speed_mps: float = typer.Option(0.5, "--moving-speed", help="Windows at least this fast also get a 'moving' row."),
    json_out: Path | None = typer.Option(
        None, "--json", dir_okay=False, help="Also write the scores (per horizon step) to this JSON file."
    ),
    kalman_calibration: Path | None = typer.Option(
        None,
        "--kalman-calibration",
        dir_okay=False,
        help="Calibration of the 'kf' row (default: the shipped one); 'kf (uncalibrated)' is the raw filter.",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """ADE/FDE and calibration (1/2-sigma coverage) of the learned predictors against the Kalman baseline, with and without its
    variance calibration."""
    import json

    from rich.markup import escape

    from vehicle_agent.config import TrackerConfig
    from vehicle_agent.prediction.checkpoint import load_checkpoint, shipped_checkpoint
    from vehicle_agent.prediction.evaluation import ScoredWindows, score_predictors
    from vehicle_agent.prediction.kalman_calibration import load_calibration
    from vehicle_agent.prediction.kalman_predictor import KalmanPredictor
    from vehicle_agent.prediction.learned import LearnedPredictor

    tracker = TrackerConfig()  # the agents' default tracker: the filter every predictor reads
    with input_errors_exit():
        paths = list(checkpoint) if checkpoint else [shipped_checkpoint("lstm"), shipped_checkpoint("transformer")]
        checkpoints = [(path, load_checkpoint(path)) for path in paths]
        shapes = {(c.config.step_s, c.config.history_steps, c.config.horizon_steps) for _, c in checkpoints}
        if len(shapes) > 1:
            raise ValueError(
                f"the checkpoints differ in (step_s, history steps, horizon steps): {sorted(shapes)}; evaluate them separately"
            )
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
                error_console.print(
                    f"[yellow]warning:[/yellow] {escape(label)} is in the training data of {escape(str(path))}: not a held-out evaluation"
                )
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
            label: {
                name: {"all": s.subset(name, step_s).to_json(), "moving": s.subset(name, step_s, moving_speed_mps).to_json()}
                for name in predictors
            }
            for label, s in scored
        }
        meta = {
            "step_s": step_s,
            "history_steps": history_steps,
            "horizon_steps": horizon_steps,
            "moving_speed_mps": moving_speed_mps,
            "checkpoints": [str(p) for p in paths],
            "tracker": dataclasses.asdict(tracker),
            "data": [label for label, _, _ in runs],
        }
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


def _print_predictor_tables(
    scored: list[tuple[str, Any]], names: list[str], step_s: float, horizon_steps: int, moving_speed_mps: float
) -> None:
    from rich.table import Table

    from vehicle_agent.prediction.evaluation import EXPECTED_IN_1_SIGMA, EXPECTED_IN_2_SIGMA

    horizon_s = horizon_steps * step_s
    summary = Table(
        title=(
            f"Predictors at the {horizon_s:.1f} s horizon (step {step_s} s); "
            f"calibrated: {EXPECTED_IN_1_SIGMA:.1%} in 1 sigma, {EXPECTED_IN_2_SIGMA:.1%} in 2 sigma"
        ),
    )
    for header in (
        "Data",
        "Subset",
        "Predictor",
        "Windows",
        "ADE m",
        f"FDE@{horizon_s:.0f}s m",
        f"1σ@{horizon_s:.0f}s",
        f"2σ@{horizon_s:.0f}s",
        "1σ all steps",
        "2σ all steps",
    ):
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
                    short,
                    subset,
                    name,
                    str(s.n_windows),
                    f"{s.ade_m:.3f}",
                    f"{s.fde_m:.3f}",
                    f"{s.in_1_sigma[-1]:.1%}",
                    f"{s.in_2_sigma[-1]:.1%}",
                    f"{s.in_1_sigma.mean():.1%}",
                    f"{s.in_2_sigma.mean():.1%}",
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
