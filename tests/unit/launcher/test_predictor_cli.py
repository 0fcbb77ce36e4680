"""`launch-scenario train-predictor`: its options are the TrainingRecipe's fields, and what they
say reaches the recipe saved in the checkpoint."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer.main
from typer.testing import CliRunner

from launcher.cli import app
from vehicle_agent.prediction.checkpoint import load_checkpoint
from vehicle_agent.prediction.model_config import KINEMATIC_SKIPS, LEARNED_KINDS
from vehicle_agent.prediction.recipe import NLL_TARGETS, TrainingRecipe


def _train_command_options() -> dict[str, list[str]]:
    group = typer.main.get_command(app)
    command = group.commands["train-predictor"]  # type: ignore[attr-defined]
    return {param.name: [*param.opts, *param.secondary_opts] for param in command.params}


def test_every_recipe_field_is_an_option_with_its_default() -> None:
    options = _train_command_options()
    for field in dataclasses.fields(TrainingRecipe):
        assert field.name in options, f"TrainingRecipe.{field.name} has no train-predictor option"
        assert options[field.name][0] == field.metadata["flag"].split("/")[0]
    assert {"out", "data", "seeds", "datasets_dir", "overwrite", "progress"} <= set(options)


def test_options_reach_the_saved_recipe(tmp_path: Path) -> None:
    out = tmp_path / "tiny.pt"
    args = [
        "train-predictor",
        "--data",
        "builtin:urban",
        "--seeds",
        "1",
        "--out",
        str(out),
        "--no-progress",
        "--kind",
        "lstm",
        "--hidden-size",
        "8",
        "--layers",
        "2",
        "--dropout",
        "0.1",
        "--world-frame",
        "--epochs",
        "1",
        "--batch-size",
        "512",
        "--stride-steps",
        "10",
        "--epsilon-m",
        "0",
        "--gradient-clip-norm",
        "0.5",
        "--threads",
        "1",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    recipe = load_checkpoint(out).training["recipe"]
    assert recipe["hidden_size"] == 8 and recipe["num_layers"] == 2 and recipe["dropout"] == 0.1 and recipe["rotate_to_heading"] is False
    assert recipe["gradient_clip_norm"] == 0.5 and recipe["max_epochs"] == 1 and recipe["epsilon_m"] == 0.0
    assert recipe["learning_rate"] == TrainingRecipe().learning_rate  # an option left out keeps the recipe's default


def test_a_bad_recipe_value_is_refused_by_name(tmp_path: Path) -> None:
    out = tmp_path / "x.pt"
    result = CliRunner().invoke(
        app, ["train-predictor", "--data", "builtin:urban", "--out", str(out), "--no-progress", "--kinematic-skip", "spline"]
    )
    assert result.exit_code == 2 and "--kinematic-skip" in result.output and "'spline' is not one of" in result.output and not out.exists()


def test_choice_fields_list_their_values_in_help() -> None:
    result = CliRunner().invoke(app, ["train-predictor", "--help"], env={"COLUMNS": "400"})
    assert result.exit_code == 0
    for values in (LEARNED_KINDS, KINEMATIC_SKIPS, NLL_TARGETS):
        assert "|".join(values) in result.output
