"""`launch-scenario experiment`: a matrix of scenarios x seeds x settings, run cell by cell, aggregated with CIs.

A run answers one scenario, one seed, one setting; a paper table needs many of them with
confidence intervals. An experiment is a TOML file (or the built-in `paper` preset, `PAPER`):

    [experiment]
    scenarios = ["builtin:urban"]            # scenario specs (default: the default scenario)
    seeds = "0-9"                            # "0-9", "0,2,5" or a list of integers
    mode = "lockstep"                        # optional, for every setting (lockstep | realtime)
    protocol = "12"                          # optional: any run key below, for every setting
    fleet = { defaults = { perception = { range_m = 50.0 } } }   # fleet table under every setting's

    [settings.fusion_ivw]                    # one row of the tables: a run recipe + what to report
    fusion = "ivw"                           # --fusion: gp | gp_exact | ivw | none | off
    netem = "paper-delay"                    # --netem: none | paper-delay | paper-delay-drop | a .toml
                                             #   path | an inline profile table { model = { ... } }
    detector = "gt_occ"                      # --detector
    phases = "random"                        # --phases
    protocol = "12"                          # --protocol (12 | 23)
    fleet = { defaults = { prediction = { kind = "lstm" } } }   # a fleet file's content, inline
    scenario_options = { ivs = 3 }           # `?name=value` options added to each scenario spec
    report = "fusion"                        # the run's metric setting it reports (default: fusion,
                                             #   or individual when fusion = "off")

    [sweeps.delay_scale]                     # one setting per value: `delay_scale=0.5`, ...
    setting = "fusion_ivw"                   # the setting it varies (its own or the preset's)
    key = "netem.model.delay_scale"          # a dotted path into that setting's table
    values = [0.5, 1.0, 2.0]

Useful sweep keys: `netem.model.delay_scale` (netem/params.py keys; a built-in profile name
becomes its table), `fleet.defaults.clock.offset_s` or `fleet.defaults.clock.sync.error_std_ms`
(vehicle_agent/config.py ClockConfig), `scenario_options.ivs` (the number of IVs, for schemes
that take it), `fleet.defaults.link.max_packet_bytes` (packet budget),
`fleet.defaults.prediction.kind` (kf | lstm | transformer), `fusion`, `detector`.

The paper preset holds the paper's five settings: `no_occlusion` (`--detector gt --fusion off`,
its individual forecasts), `individual` and `fusion` (the individual and fused forecasts of one
`--fusion gp --netem none` run), `fusion_delay` (`--netem paper-delay`) and `fusion_delay_drop`
(`--netem paper-delay-drop`): four runs per scenario and seed. A file with `preset = "paper"` in
its [experiment] table adds its settings to those.

Settings with the same recipe share one run: a cell is one (scenario, seed, recipe), a normal
run directory DIR/cells/<cell>/ (`<scenario>-seed<N>-<settings joined by +>`), run as its own
`launch-scenario run` subprocess (`--jobs` of them at a time); its inputs (fleet file, channel
profile) go to DIR/inputs/<cell>/ and its recipe to DIR/cells/<cell>/cell.json. Rerunning the same
command resumes: a cell whose metrics.json says "complete" under the same recipe is kept, an
unfinished one is moved to DIR/unfinished/ (never deleted) and run again, and a cell whose recipe
changed is an error (use another DIR). Ctrl-C (or SIGTERM) stops the running cells gracefully and
keeps the finished ones. The statistics are launcher/evaluation/aggregate.py's.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from launcher.fleet import FleetSpec, FusionChoice, PhaseChoice
from launcher.protocols import protocol_named
from launcher.scenarios import DEFAULT_SCENARIO, spec_with_option, split_spec
from netem.channel import PROFILES
from netem.profile import parse_profile
from vehicle_agent.config import DetectorKind, RunMode

CELL_FILE = "cell.json"
EXPERIMENT_FILE = "experiment.json"
REPORT_FILE = "report.md"
COMPLETE = "complete"
# runs share the machine with --jobs - 1 others, so their processes come up slower than a lone run's
DEFAULT_STARTUP_TIMEOUT_S = 120.0
# the keys of a setting table (and, but for `report`, of the [experiment] table's run defaults)
RUN_KEYS = ("mode", "fusion", "netem", "detector", "phases", "protocol", "fleet", "scenario_options")
SETTING_KEYS = (*RUN_KEYS, "report")
EXPERIMENT_KEYS = ("scenarios", "seeds", "preset", *RUN_KEYS)
SWEEP_KEYS = ("setting", "key", "values")
# what a built-in channel profile is as a profile table (a sweep over a model key needs the table)
BUILTIN_PROFILE_TABLES: dict[str, dict[str, Any]] = {"paper-delay": {"model": {"drop": False}}, "paper-delay-drop": {"model": {}}}

PAPER: dict[str, Any] = {
    "experiment": {"scenarios": [DEFAULT_SCENARIO], "seeds": "0-9"},
    "settings": {
        "no_occlusion": {"detector": "gt", "fusion": "off", "report": "individual"},
        "individual": {"detector": "gt_occ", "fusion": "gp", "netem": "none", "report": "individual"},
        "fusion": {"detector": "gt_occ", "fusion": "gp", "netem": "none", "report": "fusion"},
        "fusion_delay": {"detector": "gt_occ", "fusion": "gp", "netem": "paper-delay", "report": "fusion"},
        "fusion_delay_drop": {"detector": "gt_occ", "fusion": "gp", "netem": "paper-delay-drop", "report": "fusion"},
    },
}
PRESETS = {"paper": PAPER}


def parse_seeds(text: str | Sequence[int], source: str = "--seeds") -> tuple[int, ...]:
    """Seeds from "0-9" (inclusive), "0,2,5", a mix ("0-3,7") or a list of integers; ValueError naming `source`."""
    if not isinstance(text, str):
        if not all(isinstance(seed, int) and not isinstance(seed, bool) for seed in text):
            raise ValueError(f"{source}: seeds must be integers, got {list(text)!r}")
        seeds = [int(seed) for seed in text]
    else:
        seeds = []
        for part in text.split(","):
            match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if match is None:
                raise ValueError(f"{source}: {text!r} is not a seed list; write e.g. 0-9 or 0,2,5")
            first, last = int(match[1]), int(match[2] if match[2] is not None else match[1])
            if last < first:
                raise ValueError(f"{source}: range {part.strip()!r} runs backwards")
            seeds.extend(range(first, last + 1))
    if not seeds:
        raise ValueError(f"{source}: no seeds")
    if any(seed < 0 for seed in seeds):
        raise ValueError(f"{source}: seeds must be >= 0, got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{source}: a seed is listed twice in {text!r}")
    return tuple(seeds)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One row of the tables: the run recipe (RUN_KEYS, JSON-like) and the metric setting of the run it reports.
    sweep: (sweep name, value) for a setting a sweep made."""

    name: str
    recipe: Mapping[str, Any]
    report: str
    sweep: tuple[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    setting: str
    key: str
    values: tuple[Any, ...]

    def setting_name(self, value: Any) -> str:
        return f"{self.name}={_value_text(value)}"


@dataclasses.dataclass(frozen=True)
class Experiment:
    source: str  # the file (or "preset paper") errors and experiment.json name
    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    settings: tuple[Setting, ...]
    sweeps: tuple[Sweep, ...] = ()


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run: a scenario, a seed and a recipe, shared by the settings (in `settings`) that report from it."""

    name: str
    scenario: str  # the spec as run (with the recipe's scenario options)
    seed: int
    recipe: Mapping[str, Any]
    settings: tuple[str, ...]

    def description(self) -> dict[str, Any]:
        """What cell.json stores and a rerun compares: the scenario, seed and recipe."""
        return {"scenario": self.scenario, "seed": self.seed, "recipe": _plain(self.recipe)}


def _value_text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _plain(value: Any) -> Any:
    """A JSON round trip: what cell.json holds, so that a stored recipe compares equal to a new one."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        out[key] = (
            _deep_merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) else copy.deepcopy(value)
        )
    return out


def _check_choice(value: Any, choices: Sequence[str], where: str) -> str:
    if not isinstance(value, str) or value.lower() not in choices:
        raise ValueError(f"{where}: must be one of {', '.join(choices)}, got {value!r}")
    return value.lower()


def _check_run_keys(table: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The run keys of a setting (or [experiment]) table, each checked; ValueError naming `where` and the key."""
    out: dict[str, Any] = {}
    for key in RUN_KEYS:
        if key not in table:
            continue
        value, at = table[key], f"{where}: {key}"
        if key == "mode":
            out[key] = _check_choice(value, [m.value for m in RunMode], at)
        elif key == "fusion":
            out[key] = _check_choice(value, [f.value for f in FusionChoice], at)
        elif key == "detector":
            out[key] = _check_choice(value, [d.value for d in DetectorKind], at)
        elif key == "phases":
            out[key] = _check_choice(value, [p.value for p in PhaseChoice], at)
        elif key == "protocol":
            try:
                out[key] = protocol_named(str(value)).name
            except ValueError as error:
                raise ValueError(f"{at}: {error}") from None
        elif key == "netem":
            if isinstance(value, str):
                if value not in PROFILES and not value.endswith(".toml"):
                    raise ValueError(f"{at}: must be one of {', '.join(PROFILES)}, a .toml profile file or a profile table, got {value!r}")
            elif isinstance(value, Mapping):
                parse_profile(dict(value), at)  # ProfileError (a ValueError) naming the key
            else:
                raise ValueError(f"{at}: must be a profile name, a .toml path or a table, got {value!r}")
            out[key] = value
        elif key == "fleet":
            if not isinstance(value, Mapping):
                raise ValueError(f"{at}: must be a table (a fleet file's content), got {value!r}")
            FleetSpec.parse(value, at)
            out[key] = dict(value)
        elif key == "scenario_options":
            if not isinstance(value, Mapping) or not all(isinstance(v, (int, str)) and not isinstance(v, bool) for v in value.values()):
                raise ValueError(f"{at}: must be a table of integers or strings, e.g. {{ ivs = 3 }}, got {value!r}")
            out[key] = dict(value)
    return out


def _unknown(table: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(allowed)}")


def _table(data: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ValueError(f"{where}: [{key}] must be a table, got {value!r}")
    return dict(value)


def _setting(name: str, table: Mapping[str, Any], defaults: Mapping[str, Any], where: str, sweep: tuple[str, Any] | None = None) -> Setting:
    if not isinstance(table, Mapping):
        raise ValueError(f"{where}: must be a table, got {table!r}")
    _unknown(table, SETTING_KEYS, where)
    own = _check_run_keys(table, where)
    recipe = {"mode": RunMode.LOCKSTEP.value, **{k: v for k, v in defaults.items() if k != "fleet"}, **own}
    if "fleet" in defaults or "fleet" in own:
        recipe["fleet"] = _deep_merge(defaults.get("fleet", {}), own.get("fleet", {}))
        FleetSpec.parse(recipe["fleet"], f"{where}: fleet (over [experiment] fleet)")
    report = table.get("report", "individual" if recipe.get("fusion") == "off" else "fusion")
    if not isinstance(report, str) or not report:
        raise ValueError(f"{where}: report: must be the name of a metric setting of the run (e.g. individual, fusion), got {report!r}")
    if recipe.get("fusion") == "off" and report != "individual":
        raise ValueError(f'{where}: report: a run with fusion = "off" has only the individual setting, got {report!r}')
    return Setting(name, recipe, report, sweep)


def _set_path(table: dict[str, Any], key: str, value: Any, where: str) -> dict[str, Any]:
    """`table` with the dotted `key` set to `value` (tables created on the way; a built-in netem profile becomes its table)."""
    out = copy.deepcopy(table)
    parts = key.split(".")
    if parts[0] == "netem" and len(parts) > 1:
        netem = out.get("netem", "paper-delay-drop")
        if isinstance(netem, str):
            if netem not in BUILTIN_PROFILE_TABLES:
                raise ValueError(f"{where}: key {key!r}: the setting's netem {netem!r} has no model keys to vary; give it a profile table")
            out["netem"] = copy.deepcopy(BUILTIN_PROFILE_TABLES[netem])
    node = out
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"{where}: key {key!r}: {part!r} is not a table in the setting")
        node = child
    node[parts[-1]] = value
    return out


def parse_experiment(data: Mapping[str, Any], source: str) -> Experiment:
    """An experiment from a parsed TOML document; ValueError naming `source`, the table and the key."""
    _unknown(data, ("experiment", "settings", "sweeps"), source)
    head = _table(data, "experiment", source)
    where = f"{source} [experiment]"
    _unknown(head, EXPERIMENT_KEYS, where)
    preset = head.get("preset")
    settings_data: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"{where}: preset: unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        settings_data.update(PRESETS[preset]["settings"])
        head = {**PRESETS[preset]["experiment"], **head}
    own_settings = _table(data, "settings", source)
    clash = sorted(set(own_settings) & set(settings_data))
    if clash:
        raise ValueError(f"{source} [settings]: {', '.join(clash)} already defined by preset {preset!r}; use other names")
    settings_data.update(own_settings)
    scenarios = head.get("scenarios", [DEFAULT_SCENARIO])
    if isinstance(scenarios, str):
        scenarios = [scenarios]
    if not scenarios or not all(isinstance(s, str) and s for s in scenarios):
        raise ValueError(f"{where}: scenarios: must be a non-empty list of scenario specs, got {scenarios!r}")
    for spec in scenarios:
        try:
            split_spec(spec)
        except ValueError as error:
            raise ValueError(f"{where}: scenarios: {error}") from None
    if len(set(scenarios)) != len(scenarios):
        raise ValueError(f"{where}: scenarios: a scenario is listed twice")
    seeds = parse_seeds(head.get("seeds", "0"), f"{where}: seeds")
    defaults = _check_run_keys(head, where)
    settings = [_setting(name, table, defaults, f"{source} [settings.{name}]") for name, table in settings_data.items()]
    by_name = {setting.name: (setting, settings_data[setting.name]) for setting in settings}
    sweeps = []
    for name, table in _table(data, "sweeps", source).items():
        at = f"{source} [sweeps.{name}]"
        if not isinstance(table, Mapping):
            raise ValueError(f"{at}: must be a table, got {table!r}")
        _unknown(table, SWEEP_KEYS, at)
        missing = [key for key in SWEEP_KEYS if key not in table]
        if missing:
            raise ValueError(f"{at}: missing key(s) {', '.join(missing)}")
        base, key, values = table["setting"], table["key"], table["values"]
        if base not in by_name:
            raise ValueError(f"{at}: setting: no setting {base!r}; defined: {', '.join(by_name)}")
        if not isinstance(key, str) or key.split(".")[0] not in RUN_KEYS or "" in key.split("."):
            raise ValueError(f"{at}: key: must be a dotted path starting with one of {', '.join(RUN_KEYS)}, got {key!r}")
        if not isinstance(values, list) or not values or len(set(map(repr, values))) != len(values):
            raise ValueError(f"{at}: values: must be a non-empty list of distinct values, got {values!r}")
        sweep = Sweep(name, base, key, tuple(values))
        base_table = dict(by_name[base][1])
        if key.split(".")[0] in defaults and key.split(".")[0] not in base_table:
            base_table[key.split(".")[0]] = copy.deepcopy(defaults[key.split(".")[0]])
        for value in values:
            setting_name = sweep.setting_name(value)
            if setting_name in by_name:
                raise ValueError(f"{at}: value {value!r} makes setting {setting_name!r}, which already exists")
            varied = _set_path(base_table, key, value, at)
            setting = _setting(setting_name, varied, defaults, f"{at} value {_value_text(value)}", (name, value))
            settings.append(setting)
            by_name[setting_name] = (setting, varied)
        sweeps.append(sweep)
    if not settings:
        raise ValueError(f'{source}: no settings: give [settings.<name>] tables or preset = "paper"')
    return Experiment(source, tuple(scenarios), seeds, tuple(settings), tuple(sweeps))


def load_experiment(path: Path | None, preset: str | None = None, scenarios: Sequence[str] = (), seeds: str | None = None) -> Experiment:
    """The experiment of file `path` and/or `preset`, with the command line's scenarios and seeds over the file's."""
    if path is None and preset is None:
        raise ValueError("give an experiment file (TOML) or --preset paper")
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ValueError(f"experiment file {path} does not exist") from None
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"experiment file {path}: not valid TOML: {error}") from None
        source = f"experiment file {path}"
    else:
        data, source = {}, f"preset {preset}"
    if preset is not None:
        head = dict(data.get("experiment", {}))
        if head.get("preset", preset) != preset:
            raise ValueError(f"{source}: sets preset {head['preset']!r}, but the command line asks for --preset {preset}")
        data = {**data, "experiment": {**head, "preset": preset}}
    if scenarios:
        data = {**data, "experiment": {**data.get("experiment", {}), "scenarios": list(scenarios)}}
    experiment = parse_experiment(data, source)
    if seeds is not None:
        experiment = dataclasses.replace(experiment, seeds=parse_seeds(seeds))
    return experiment


def _scenario_tag(spec: str) -> str:
    _, argument, options = split_spec(spec)
    stem = Path(argument.rstrip("/")).name or argument
    stem = stem.removesuffix(".npz")
    tag = "-".join([stem, *(f"{k}{v}" for k, v in options.items())])
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", tag) or "scenario"


def plan_cells(experiment: Experiment) -> list[Cell]:
    """The experiment's runs: one per scenario, seed and distinct recipe, in settings order."""
    cells: list[Cell] = []
    tags: dict[str, str] = {}
    for index, spec in enumerate(experiment.scenarios):
        tag = _scenario_tag(spec)
        tags[spec] = tag if tag not in tags.values() else f"{tag}-{index}"
    for spec in experiment.scenarios:
        for seed in experiment.seeds:
            groups: dict[str, list[Setting]] = {}
            for setting in experiment.settings:
                groups.setdefault(json.dumps(_plain(setting.recipe), sort_keys=True), []).append(setting)
            for group in groups.values():
                recipe = group[0].recipe
                scenario = spec
                for option, value in recipe.get("scenario_options", {}).items():
                    scenario = spec_with_option(scenario, option, value)
                names = tuple(setting.name for setting in group)
                cell_name = re.sub(r"[^A-Za-z0-9_.=+-]+", "_", f"{tags[spec]}-seed{seed}-{'+'.join(names)}")
                cells.append(Cell(cell_name, scenario, seed, recipe, names))
    return cells


def _toml_value(value: Any) -> str:
    """`value` as a TOML value, tables inline (enough for fleet files and channel profiles)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else "nan" if math.isnan(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {value!r} to TOML")


def to_toml(table: Mapping[str, Any]) -> str:
    return "".join(f"{json.dumps(str(key))} = {_toml_value(value)}\n" for key, value in table.items())


def cell_command(cell: Cell, out: Path, startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S) -> list[str]:
    """The `launch-scenario run` command of `cell` (run directory out/cells/<cell>), writing its
    fleet file and channel profile under out/inputs/<cell>/. startup_timeout_s: --startup-timeout
    and --tick-timeout, not part of the recipe (they change no result)."""
    inputs = out / "inputs" / cell.name
    inputs.mkdir(parents=True, exist_ok=True)
    recipe = cell.recipe
    args = [sys.executable, "-m", "launcher", "run", "--scenario", cell.scenario, "--seed", str(cell.seed)]
    args += ["--mode", recipe.get("mode", RunMode.LOCKSTEP.value), "--out", str(out / "cells" / cell.name), "--no-progress"]
    # cells share the machine: a step's acknowledgements may take as long as a start-up
    args += ["--startup-timeout", f"{startup_timeout_s:g}", "--tick-timeout", f"{startup_timeout_s:g}"]
    for key in ("fusion", "detector", "phases", "protocol"):
        if key in recipe:
            args += [f"--{key}", str(recipe[key])]
    netem = recipe.get("netem")
    if isinstance(netem, Mapping):
        profile = inputs / "profile.toml"
        profile.write_text(to_toml({"name": f"{cell.name}", **netem}))
        args += ["--netem", str(profile)]
    elif netem is not None:
        args += ["--netem", netem]
    if "fleet" in recipe:
        fleet = inputs / "fleet.toml"
        fleet.write_text(to_toml(recipe["fleet"]))
        args += ["--fleet", str(fleet)]
    (inputs / CELL_FILE).write_text(json.dumps({**cell.description(), "settings": list(cell.settings)}, indent=2))
    return args


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def cell_state(cell: Cell, out: Path) -> str:
    """ "new" (no directory), "complete" (finished under this recipe) or "unfinished"; ValueError
    when the directory holds a run of another recipe (the experiment changed: use another DIR)."""
    run_dir = out / "cells" / cell.name
    if not run_dir.exists():
        return "new"
    stored = read_json(run_dir / CELL_FILE) or read_json(out / "inputs" / cell.name / CELL_FILE)
    if stored is not None:
        described = {key: stored.get(key) for key in ("scenario", "seed", "recipe")}
        if described != cell.description():
            raise ValueError(
                f"{run_dir}: this cell was run with another recipe ({json.dumps(described, sort_keys=True)}; now "
                f"{json.dumps(cell.description(), sort_keys=True)}): the experiment changed; use another --out DIR"
            )
    metrics = read_json(run_dir / "metrics.json")
    if stored is not None and (run_dir / CELL_FILE).is_file() and metrics is not None and metrics.get("status") == COMPLETE:
        return COMPLETE
    return "unfinished"


def move_aside(run_dir: Path, out: Path) -> Path:
    """Move an unfinished cell's directory to out/unfinished/<cell>-<k> and its log beside it (kept for
    inspection, never deleted)."""
    target_dir = out / "unfinished"
    target_dir.mkdir(parents=True, exist_ok=True)
    k = 1
    while (target := target_dir / f"{run_dir.name}-{k}").exists():
        k += 1
    shutil.move(str(run_dir), str(target))
    log = out / "logs" / f"{run_dir.name}.log"
    if log.is_file():  # the experiment's log of that attempt goes with it
        shutil.move(str(log), str(target_dir / f"{target.name}.log"))
    return target


@dataclasses.dataclass
class RunningCell:
    cell: Cell
    process: subprocess.Popen[bytes]
    log: Any


class ExperimentInterrupted(Exception):
    """Ctrl-C or SIGTERM: the running cells were stopped, the finished ones kept."""


def run_cells(
    cells: Sequence[Cell],
    out: Path,
    jobs: int,
    on_done: Callable[[Cell, int], None] = lambda cell, rc: None,
    stop_timeout_s: float = 120.0,
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S,
) -> dict[str, int]:
    """Run `cells` (`jobs` at a time), each `launch-scenario run` in its own session with its output
    in out/logs/<cell>.log; returns each cell's exit status. On KeyboardInterrupt every running cell
    gets SIGTERM (a run's graceful stop, as Ctrl-C) and is waited for (SIGKILL after `stop_timeout_s`), its
    cell.json written, then ExperimentInterrupted is raised."""
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    (out / "logs").mkdir(parents=True, exist_ok=True)
    pending = list(cells)
    running: list[RunningCell] = []
    results: dict[str, int] = {}

    def finish(item: RunningCell, rc: int, stopped: bool = False) -> None:
        item.log.close()
        run_dir = out / "cells" / item.cell.name
        if run_dir.is_dir():  # the recipe beside the run it made (also for an interrupted one: a rerun compares it)
            shutil.copyfile(out / "inputs" / item.cell.name / CELL_FILE, run_dir / CELL_FILE)
        results[item.cell.name] = rc
        if not stopped:  # a cell the interrupt stopped is neither done nor failed: a rerun runs it again
            on_done(item.cell, rc)

    try:
        while pending or running:
            while pending and len(running) < jobs:
                cell = pending.pop(0)
                args = cell_command(cell, out, startup_timeout_s)
                log = (out / "logs" / f"{cell.name}.log").open("wb")
                # its own session: a terminal's Ctrl-C reaches the experiment only, which stops the cells itself
                process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
                running.append(RunningCell(cell, process, log))
            time.sleep(0.2)
            for item in [item for item in running if item.process.poll() is not None]:
                running.remove(item)
                finish(item, int(item.process.returncode))
    except KeyboardInterrupt:
        for item in running:
            # SIGTERM, a run's graceful stop as Ctrl-C is: unlike SIGINT, no parent can have left it ignored
            item.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + stop_timeout_s
        for item in running:
            try:
                item.process.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                os.killpg(item.process.pid, signal.SIGKILL)
                item.process.wait()
            finish(item, int(item.process.returncode), stopped=True)
        raise ExperimentInterrupted(
            f"{len(running)} running cell(s) stopped, {len(cells) - len(pending) - len(running)} finished"
        ) from None
    return results


def build_results(experiment: Experiment, cells: Sequence[Cell], out: Path, interval: str = "t") -> dict[str, Any]:
    """experiment.json's content from the cells' metrics.json files (cells not complete are left out and listed)."""
    from launcher.evaluation.aggregate import CONFIDENCE, sample_values, summarize_recovery, summarize_setting

    cell_metrics: dict[str, dict[str, Any] | None] = {}
    cell_entries: dict[str, Any] = {}
    for cell in cells:
        metrics = read_json(out / "cells" / cell.name / "metrics.json")
        status = metrics.get("status", "unknown") if metrics is not None else "missing"
        cell_metrics[cell.name] = metrics if status == COMPLETE else None
        cell_entries[cell.name] = {"scenario": cell.scenario, "seed": cell.seed, "settings": list(cell.settings), "status": status}
    by_setting: dict[str, dict[tuple[str, int], dict[str, Any]]] = {s.name: {} for s in experiment.settings}
    reports = {s.name: s.report for s in experiment.settings}
    warnings = []
    for cell in cells:
        metrics = cell_metrics[cell.name]
        for name in cell.settings:
            if metrics is None:
                continue
            if not any(reports[name] in v.get("settings", {}) for v in metrics.get("vehicles", {}).values()):
                warnings.append(f"{cell.name}: no vehicle has metric setting {reports[name]!r} (setting {name} reports it)")
            by_setting[name][(cell.scenario, cell.seed)] = sample_values(metrics, reports[name])
    settings: dict[str, Any] = {}
    for setting in experiment.settings:
        samples = list(by_setting[setting.name].values())
        entry: dict[str, Any] = {"report": setting.report, "recipe": _plain(setting.recipe)}
        if setting.sweep is not None:
            entry["sweep"] = {"name": setting.sweep[0], "value": setting.sweep[1]}
        entry["samples"] = [f"{scenario}#seed{seed}" for scenario, seed in by_setting[setting.name]]
        settings[setting.name] = entry | summarize_setting(samples, interval)
    results: dict[str, Any] = {
        "source": experiment.source,
        "scenarios": list(experiment.scenarios),
        "seeds": list(experiment.seeds),
        "interval": interval,
        "confidence": CONFIDENCE,
        "sample": "one (scenario, seed); its fleet value of a metric is the mean over the vehicles that define it",
        "settings": settings,
    }
    paper = ("no_occlusion", "individual")
    if all(name in by_setting for name in paper):
        keys = [(spec, seed) for spec in experiment.scenarios for seed in experiment.seeds]

        def tsr(name: str) -> list[float]:
            return [by_setting[name][k]["metrics"]["tsr_0_5"] if k in by_setting[name] else math.nan for k in keys]

        fused = [s.name for s in experiment.settings if s.report == "fusion"]
        ratios = {name: summarize_recovery(tsr(name), tsr("individual"), tsr("no_occlusion"), interval) for name in fused}
        if "fusion" in ratios:
            results["recovery_ratio"] = ratios["fusion"]
        results["recovery_ratio_by_setting"] = ratios
    results["sweeps"] = {
        sweep.name: {
            "setting": sweep.setting,
            "key": sweep.key,
            "values": list(sweep.values),
            "settings": [sweep.setting_name(v) for v in sweep.values],
        }
        for sweep in experiment.sweeps
    }
    results["cells"] = cell_entries
    results["incomplete"] = [name for name, entry in cell_entries.items() if entry["status"] != COMPLETE]
    results["warnings"] = warnings
    return results


def run_experiment(
    experiment: Experiment,
    out: Path,
    jobs: int = 1,
    interval: str = "t",
    console: Any = None,
    show_progress: bool = True,
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S,
) -> dict[str, Any]:
    """Run the experiment's cells not yet complete in `out` and aggregate all of them: experiment.json,
    report.md and the plots. ExperimentInterrupted on Ctrl-C (finished cells kept; rerun to resume)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from launcher.evaluation.aggregate import INTERVALS
    from launcher.evaluation.experiment_report import write_experiment_report

    if interval not in INTERVALS:
        raise ValueError(f"--interval must be one of {', '.join(INTERVALS)}, got {interval!r}")
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    console = console or Console(stderr=True)
    cells = plan_cells(experiment)
    states = {cell.name: cell_state(cell, out) for cell in cells}  # a changed recipe fails before anything runs
    for cell in cells:
        if states[cell.name] == "unfinished":
            moved = move_aside(out / "cells" / cell.name, out)
            console.print(f"cell {cell.name} was unfinished: moved to {moved}, running it again", highlight=False)
    todo = [cell for cell in cells if states[cell.name] != COMPLETE]
    done = len(cells) - len(todo)
    if done:
        console.print(f"{done} of {len(cells)} cells already complete in {out}: kept", highlight=False)
    columns = (TextColumn("cells"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn())
    failed: list[str] = []
    # the time left from every cell this session finished (rich's default looks back 30 s only: less than a cell)
    with Progress(*columns, console=console, disable=not show_progress, speed_estimate_period=7 * 24 * 3600.0) as progress:
        task = progress.add_task("cells", total=len(cells), completed=done)

        def on_done(cell: Cell, rc: int) -> None:
            status = (read_json(out / "cells" / cell.name / "metrics.json") or {}).get("status")
            if status != COMPLETE:
                failed.append(cell.name)
                console.print(f"[yellow]cell {cell.name}[/yellow]: exit {rc}, status {status}; see {out / 'logs' / (cell.name + '.log')}")
            progress.advance(task)

        run_cells(todo, out, jobs, on_done, startup_timeout_s=startup_timeout_s)
    results = build_results(experiment, cells, out, interval)
    (out / EXPERIMENT_FILE).write_text(json.dumps(results, indent=2))
    write_experiment_report(results, out)
    return results
