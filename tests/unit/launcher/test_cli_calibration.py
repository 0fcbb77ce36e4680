"""`launch-scenario calibrate-kalman` and the calibrated/uncalibrated rows of `evaluate-predictor`."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from launcher.cli import app
from vehicle_agent.prediction.kalman_calibration import KalmanCalibration


def test_calibrate_then_evaluate(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cal.json"
    result = runner.invoke(
        app, ["calibrate-kalman", "--data", "builtin:urban", "--seeds", "1", "--horizon-s", "2.0", "--out", str(out), "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    assert "vehicle, 1 detections: variance scale" in result.output and out.is_file()
    cal = KalmanCalibration.load(out)
    assert cal.times_s.size == 20 and cal.meta["data"] == ["builtin:urban#seed=1"]
    scores = tmp_path / "scores.json"
    result = runner.invoke(
        app,
        [
            "evaluate-predictor",
            "--data",
            "builtin:urban",
            "--seeds",
            "2",
            "--kalman-calibration",
            str(out),
            "--json",
            str(scores),
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    results = json.loads(scores.read_text())["results"]["builtin:urban#seed=2"]
    raw, calibrated = results["kf (uncalibrated)"]["all"], results["kf"]["all"]
    assert raw["ade_m"] == calibrated["ade_m"]  # the calibration changes variances only
    assert abs(sum(calibrated["in_2_sigma"]) / 20 - 0.865) < 0.1 < abs(sum(raw["in_2_sigma"]) / 20 - 0.865)


def test_calibrate_refuses_bad_options(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app, ["calibrate-kalman", "--data", "builtin:urban", "--horizon-s", "0", "--out", str(tmp_path / "x.json"), "--no-progress"]
    )
    assert result.exit_code == 2 and "must be positive" in result.output and not (tmp_path / "x.json").exists()
