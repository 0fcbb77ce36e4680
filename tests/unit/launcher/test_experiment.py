"""Experiment files, seed lists, the cell plan, resuming (fake cell results, no processes) and the aggregation."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from launcher.experiment import (
    CELL_FILE,
    Cell,
    build_results,
    cell_command,
    cell_state,
    load_experiment,
    parse_experiment,
    parse_seeds,
    plan_cells,
    run_experiment,
    to_toml,
)


def test_seed_lists() -> None:
    assert parse_seeds("0-9") == tuple(range(10))
    assert parse_seeds("0,2,5") == (0, 2, 5)
    assert parse_seeds("0-2, 7") == (0, 1, 2, 7)
    assert parse_seeds([3, 1]) == (3, 1)
    for bad, message in (("5-2", "runs backwards"), ("a", "not a seed list"), ("1,1", "listed twice"), ("", "not a seed list")):
        with pytest.raises(ValueError, match=message):
            parse_seeds(bad)


def test_paper_preset_has_the_five_settings_in_four_runs_per_seed() -> None:
    experiment = load_experiment(None, "paper", ["builtin:urban"], "0-1")
    assert [s.name for s in experiment.settings] == ["no_occlusion", "individual", "fusion", "fusion_delay", "fusion_delay_drop"]
    assert experiment.seeds == (0, 1)
    cells = plan_cells(experiment)
    assert len(cells) == 8
    assert [c.name for c in cells[:4]] == [
        "urban-seed0-no_occlusion",
        "urban-seed0-individual+fusion",
        "urban-seed0-fusion_delay",
        "urban-seed0-fusion_delay_drop",
    ]
    assert cells[0].recipe["detector"] == "gt" and cells[0].recipe["fusion"] == "off"
    assert dict(cells[2].recipe) == {"mode": "lockstep", "detector": "gt_occ", "fusion": "gp", "netem": "paper-delay"}


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return path


def test_file_with_sweeps_and_defaults(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        """
[experiment]
scenarios = ["builtin:urban"]
seeds = [0, 1]
protocol = "12"
fleet = { defaults = { perception = { range_m = 40.0 } } }

[settings.ivw]
fusion = "ivw"
netem = "paper-delay"
fleet = { defaults = { prediction = { kind = "kf" } } }

[sweeps.delay_scale]
setting = "ivw"
key = "netem.model.delay_scale"
values = [0.5, 2.0]

[sweeps.clock]
setting = "ivw"
key = "fleet.defaults.clock.offset_s"
values = [0.0, 0.1]
""",
    )
    experiment = load_experiment(path)
    names = [s.name for s in experiment.settings]
    assert names == ["ivw", "delay_scale=0.5", "delay_scale=2", "clock=0", "clock=0.1"]
    scaled = experiment.settings[2]
    assert scaled.recipe["netem"] == {"model": {"drop": False, "delay_scale": 2.0}}  # paper-delay as a table
    assert scaled.recipe["fleet"] == {"defaults": {"perception": {"range_m": 40.0}, "prediction": {"kind": "kf"}}}
    assert scaled.recipe["protocol"] == "12" and scaled.report == "fusion" and scaled.sweep == ("delay_scale", 2.0)
    assert experiment.settings[4].recipe["fleet"]["defaults"]["clock"] == {"offset_s": 0.1}
    assert len(plan_cells(experiment)) == 10


def test_a_file_adds_to_the_preset(tmp_path: Path) -> None:
    path = _write(tmp_path, '[experiment]\npreset = "paper"\nseeds = "3"\n[settings.ivw]\nfusion = "ivw"\n')
    experiment = load_experiment(path)
    assert [s.name for s in experiment.settings][-2:] == ["fusion_delay_drop", "ivw"] and experiment.seeds == (3,)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[experiment]\ncolour = "red"', r"exp.toml \[experiment\]: unknown key\(s\) 'colour'"),
        ('[settings.a]\nfusion = "magic"', r"exp.toml \[settings.a\]: fusion: must be one of gp, gp-exact, ivw, none, off"),
        ('[settings.a]\nnetem = "lossy"', r"\[settings.a\]: netem: must be one of none, paper-delay"),
        ("[settings.a]\nnetem = { model = { delay_scale = -1 } }", r"\[settings.a\]: netem.*delay_scale"),
        ("[settings.a]\nfleet = { defaults = { colour = 1 } }", r"\[settings.a\]: fleet.*colour"),
        ('[settings.a]\nprotocol = "99"', r"\[settings.a\]: protocol: unknown evaluation protocol '99'"),
        ('[settings.a]\nfusion = "off"\nreport = "fusion"', r"\[settings.a\]: report: a run with fusion = \"off\""),
        ("[settings.a]\nspeed = 3", r"\[settings.a\]: unknown key\(s\) 'speed'"),
        ('[settings.a]\n[sweeps.s]\nsetting = "b"\nkey = "fusion"\nvalues = ["ivw"]', r"\[sweeps.s\]: setting: no setting 'b'"),
        ('[settings.a]\n[sweeps.s]\nsetting = "a"\nkey = "colour.x"\nvalues = [1]', r"\[sweeps.s\]: key: must be a dotted path"),
        ('[settings.a]\n[sweeps.s]\nsetting = "a"\nkey = "fusion"', r"\[sweeps.s\]: missing key\(s\) values"),
        ('[settings.a]\nnetem = "none"\n[sweeps.s]\nsetting = "a"\nkey = "netem.model.delay_scale"\nvalues = [1]', "no model keys"),
        ('[experiment]\nseeds = "2-1"\n[settings.a]', r"\[experiment\]: seeds: range '2-1' runs backwards"),
        ('[experiment]\nscenarios = ["nowhere:x"]\n[settings.a]', r"\[experiment\]: scenarios:"),
        ("[experiment]\n", "no settings"),
        ("[settings\n", "not valid TOML"),
    ],
)
def test_bad_files_name_the_file_table_and_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_experiment(_write(tmp_path, text))


def test_the_cell_command_writes_its_inputs(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        '[experiment]\nscenarios = ["builtin:urban"]\n[settings.a]\nfusion = "ivw"\n'
        "netem = { model = { delay_scale = 2.0, range_m = inf } }\nfleet = { defaults = { link = { max_packet_bytes = 800 } } }\n",
    )
    (cell,) = plan_cells(load_experiment(path))
    args = cell_command(cell, tmp_path / "out")
    inputs = tmp_path / "out" / "inputs" / cell.name
    assert args[args.index("--startup-timeout") + 1] == "120"
    assert args[args.index("--fusion") + 1] == "ivw" and args[args.index("--out") + 1] == str(tmp_path / "out" / "cells" / cell.name)
    assert tomllib.loads((inputs / "profile.toml").read_text())["model"] == {"delay_scale": 2.0, "range_m": float("inf")}
    assert tomllib.loads((inputs / "fleet.toml").read_text()) == {"defaults": {"link": {"max_packet_bytes": 800}}}
    assert json.loads((inputs / CELL_FILE).read_text())["recipe"]["fusion"] == "ivw"
    assert tomllib.loads(to_toml({"a": [1, "x", {"b": True}]})) == {"a": [1, "x", {"b": True}]}


# --- resume, with fake cell results -------------------------------------------------------------


def _vehicle(tsr: float, ade: float) -> dict[str, Any]:
    setting = {"ade_m": ade, "fde_m": 2 * ade, "mr": 0.1, "tsr_0_5": tsr, "in_2_sigma": 0.8, "ade_by_step_m": [ade / 2, ade]}
    setting["by_class"] = {"car": dict(setting)}
    return {"settings": {"individual": setting, "fusion": setting}, "packets": {"sent": 0}, "runtime_ms": {"tick_p50": 12.0}}


def _fake_cell(out: Path, cell: Cell, status: str = "complete", tsr: float = 0.5, with_cell_json: bool = True) -> Path:
    """A cell's run directory as a finished run leaves it: metrics.json (and cell.json)."""
    run_dir = out / "cells" / cell.name
    run_dir.mkdir(parents=True)
    metrics = {"status": status, "vehicles": {"iv_0": _vehicle(tsr, 1.0 - tsr), "iv_1": _vehicle(tsr + 0.1, 0.9 - tsr)}, "channel": {}}
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    if with_cell_json:
        (run_dir / CELL_FILE).write_text(json.dumps({**cell.description(), "settings": list(cell.settings)}))
    return run_dir


def test_cell_states(tmp_path: Path) -> None:
    cells = plan_cells(load_experiment(None, "paper", ["builtin:urban"], "0"))
    assert cell_state(cells[0], tmp_path) == "new"
    _fake_cell(tmp_path, cells[0])
    assert cell_state(cells[0], tmp_path) == "complete"
    _fake_cell(tmp_path, cells[1], status="interrupted")
    assert cell_state(cells[1], tmp_path) == "unfinished"
    _fake_cell(tmp_path, cells[2], with_cell_json=False)  # its launcher was killed before the recipe was stored
    assert cell_state(cells[2], tmp_path) == "unfinished"
    changed = load_experiment(None, "paper", ["builtin:urban"], "0")
    moved = Cell(cells[0].name, cells[0].scenario, 0, {**cells[0].recipe, "detector": "noisy"}, cells[0].settings)
    assert changed.settings
    with pytest.raises(ValueError, match="was run with another recipe.*use another --out DIR"):
        cell_state(moved, tmp_path)


def test_a_rerun_keeps_complete_cells_and_moves_unfinished_ones_aside(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    experiment = load_experiment(None, "paper", ["builtin:urban"], "0-1")
    cells = plan_cells(experiment)
    complete = [_fake_cell(tmp_path, cell, tsr=0.4 + 0.05 * k) for k, cell in enumerate(cells[:6])]
    before = {path: (path / "metrics.json").stat().st_mtime_ns for path in complete}
    _fake_cell(tmp_path, cells[6], status="interrupted")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / f"{cells[6].name}.log").write_text("stopped\n")
    ran: list[str] = []

    def fake_run_cells(todo: list[Cell], out: Path, jobs: int, on_done: Any, startup_timeout_s: float) -> dict[str, int]:
        for cell in todo:
            ran.append(cell.name)
            _fake_cell(out, cell, tsr=0.6)
            on_done(cell, 0)
        return {cell.name: 0 for cell in todo}

    monkeypatch.setattr("launcher.experiment.run_cells", fake_run_cells)
    results = run_experiment(experiment, tmp_path, jobs=2, show_progress=False)
    assert ran == [cells[6].name, cells[7].name]
    assert {path: (path / "metrics.json").stat().st_mtime_ns for path in complete} == before
    aside = tmp_path / "unfinished" / f"{cells[6].name}-1"
    assert json.loads((aside / "metrics.json").read_text())["status"] == "interrupted"
    assert (tmp_path / "unfinished" / f"{cells[6].name}-1.log").read_text() == "stopped\n"
    assert set(results["settings"]) == {"no_occlusion", "individual", "fusion", "fusion_delay", "fusion_delay_drop"}
    assert all(entry["n_seeds"] == 2 for entry in results["settings"].values()) and results["incomplete"] == []
    stored = json.loads((tmp_path / "experiment.json").read_text())
    assert stored["interval"] == "t" and stored["settings"]["fusion"]["mean"]["tsr_0_5"] == results["settings"]["fusion"]["mean"]["tsr_0_5"]
    assert (tmp_path / "report.md").read_text().startswith("# Experiment results")


def test_build_results_recovery_ratio_and_incomplete_cells(tmp_path: Path) -> None:
    experiment = parse_experiment({"experiment": {"preset": "paper", "scenarios": ["builtin:urban"], "seeds": "0-2"}}, "test")
    cells = plan_cells(experiment)
    # per seed: no_occlusion, individual+fusion (same TSR for both), fusion_delay, fusion_delay_drop
    tsr = {0: (0.9, 0.5, 0.5, 0.5), 1: (0.8, 0.4, 0.4, 0.4), 2: (0.5, 0.5, 0.5, 0.5)}
    for cell in cells:
        _fake_cell(tmp_path, cell, tsr=tsr[cell.seed][cells.index(cell) % 4], status="complete" if cell.seed < 2 else "failed")
    results = build_results(experiment, cells, tmp_path)
    assert results["incomplete"] == [cell.name for cell in cells[8:]]
    assert results["settings"]["no_occlusion"]["n_seeds"] == 2
    assert results["settings"]["no_occlusion"]["per_seed"]["tsr_0_5"] == [pytest.approx(0.95), pytest.approx(0.85)]
    # individual and fusion come from one run here, so fusion recovers nothing: ratio 0 on both seeds
    assert results["recovery_ratio"]["per_seed"] == [0.0, 0.0, None]
    assert results["recovery_ratio"]["n_excluded"] == 1 and results["recovery_ratio"]["mean"] == 0.0
    assert results["settings"]["fusion"]["by_class"]["car"]["mean"]["tsr_0_5"] == pytest.approx(0.5)
    assert results["warnings"] == []


def test_a_sweep_gets_its_table_and_plot(tmp_path: Path) -> None:
    data = {
        "experiment": {"scenarios": ["builtin:urban"], "seeds": "0-1"},
        "settings": {"ivw": {"fusion": "ivw", "netem": "paper-delay"}, "odd": {"fusion": "ivw", "report": "fusion_x"}},
        "sweeps": {"delay_scale": {"setting": "ivw", "key": "netem.model.delay_scale", "values": [0.5, 2.0]}},
    }
    experiment = parse_experiment(data, "test")
    cells = plan_cells(experiment)
    for cell in cells:
        netem = cell.recipe.get("netem")
        scale = netem["model"].get("delay_scale") if isinstance(netem, dict) else None
        tsr = 0.7 - 0.1 * scale if scale is not None else 0.6
        _fake_cell(tmp_path, cell, tsr=tsr + 0.01 * cell.seed)
    results = build_results(experiment, cells, tmp_path)
    from launcher.evaluation.experiment_report import render_report, sweep_plot_file, write_experiment_report

    assert results["sweeps"]["delay_scale"]["settings"] == ["delay_scale=0.5", "delay_scale=2"]
    assert results["settings"]["delay_scale=2"]["mean"]["tsr_0_5"] == pytest.approx(0.555)  # two vehicles, two seeds
    assert results["warnings"] == [f"{cells[1].name}: no vehicle has metric setting 'fusion_x' (setting odd reports it)"] + [
        f"{cells[5].name}: no vehicle has metric setting 'fusion_x' (setting odd reports it)"
    ]
    write_experiment_report(results, tmp_path)
    assert "| 0.5 | 0.295 ± 0.064 |" in render_report(results)  # ADE per seed 0.30, 0.29
    assert (tmp_path / sweep_plot_file("delay_scale")).stat().st_size > 10_000
