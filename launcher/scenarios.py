"""Scenario specs the launcher understands, e.g. `builtin:urban`, `file:path/to/scene.npz` or `av2:<log dir>?ivs=3`.

The built-in scenes are generated from the run seed:

    builtin:urban[?ivs=K]                one signalised intersection, K (1 .. 8) IVs
    builtin:grid[?ivs=K&agents=N&rows=R&cols=C]  R x C grid of them (default 3 x 3, at most 5 x 5), K IVs
                                         (up to 8 per intersection) in groups, N other moving agents
                                         (default 40 per intersection)

A spec is `scheme:argument`, where the argument of the real-data schemes is a path that may
end in `?name=value&...` options:

    av2:<log dir>[?ivs=K]                Argoverse 2 sensor log directory
    l5kit:<zarr dir>[?ivs=K&scene=S&agents=near|stretches|all]  Lyft L5 zarr group (or a folder holding one)
    ethucy:<file.txt>                    ETH/UCY pedestrian file (no IVs: convert and evaluate only)
    av2-forecasting:<parquet or dir>[?ivs=K]  Argoverse 2 motion-forecasting scenario (scenario_*.parquet)
    v2x-seq:<dir>[?scene=S]              V2X-Seq-TFD cooperative scene (IVs: the ego vehicle and the infrastructure)
    deepaccident:<root>?scenario=<type>/<name>  DeepAccident V2X scenario (its five agents are the IVs)
    opv2v:<scenario dir>                 OPV2V / V2XSet scenario (<cav id>/NNNNNN.yaml; every CAV and roadside unit is an IV)
    v2v4real:<scenario dir>              V2V4Real scenario (the two CAVs' folders; both CAVs are IVs)

`ivs` is K, the number of virtual IVs (the recording vehicle plus the K-1 longest-lived
vehicles near it; default 4, fewer when the log has fewer; see vehicle_agent/scenario/virtual_ivs.py).
"""

from __future__ import annotations

import dataclasses
import os
import urllib.parse
from collections.abc import Callable
from pathlib import Path

from vehicle_agent.scenario.conversion import ProgressFn, silent
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.scenario.virtual_ivs import DEFAULT_N_IVS, IvSelection

# (path or name after the scheme, run seed, options after '?', progress) -> scenario
Loader = Callable[[str, int, dict[str, str], ProgressFn], Scenario]


@dataclasses.dataclass(frozen=True)
class ScenarioSource:
    scheme: str
    summary: str
    load: Loader
    options: tuple[str, ...] = ()  # option names accepted after '?'


def _builtin(name: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.urban import generate_urban
    from vehicle_agent.scenario.urban.scene import MAX_IVS

    if name == "grid":
        return _builtin_grid(seed, options)
    if name != "urban":
        raise ValueError(f"unknown built-in scenario {name!r}; available: builtin:urban, builtin:grid")
    if unknown := set(options) - {"ivs"}:
        raise ValueError(f"builtin:urban takes only the option ivs, got {', '.join(sorted(unknown))}")
    n_ivs = _int_option(options, "ivs", 4, minimum=1)
    if n_ivs > MAX_IVS:
        raise ValueError(f"builtin:urban has room for at most {MAX_IVS} IVs (two per approach), got ivs={n_ivs}")
    return generate_urban(seed, n_ivs=n_ivs)


def _builtin_grid(seed: int, options: dict[str, str]) -> Scenario:
    from vehicle_agent.scenario.grid import generate_grid
    from vehicle_agent.scenario.grid.network import MAX_ROWS_COLS
    from vehicle_agent.scenario.grid.scene import DEFAULT_AGENTS_PER_NODE, MAX_AGENTS_PER_NODE, MAX_IVS_PER_NODE

    rows, cols = _int_option(options, "rows", 3, minimum=1), _int_option(options, "cols", 3, minimum=1)
    for name, value in (("rows", rows), ("cols", cols)):
        if value > MAX_ROWS_COLS:
            raise ValueError(f"builtin:grid has at most {MAX_ROWS_COLS} intersections per side, got {name}={value}")
    nodes = rows * cols
    n_ivs = _int_option(options, "ivs", 4, minimum=1)
    if n_ivs > MAX_IVS_PER_NODE * nodes:
        raise ValueError(
            f"builtin:grid with {rows}x{cols} intersections has room for at most {MAX_IVS_PER_NODE * nodes} IVs, got ivs={n_ivs}"
        )
    n_agents = _int_option(options, "agents", DEFAULT_AGENTS_PER_NODE * nodes, minimum=0)
    if n_agents > MAX_AGENTS_PER_NODE * nodes:
        raise ValueError(
            f"builtin:grid with {rows}x{cols} intersections takes at most {MAX_AGENTS_PER_NODE * nodes} agents, got agents={n_agents}"
        )
    return generate_grid(seed, n_ivs=n_ivs, n_agents=n_agents, rows=rows, cols=cols)


def _file(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    return Scenario.load(Path(path))


def _selection(options: dict[str, str]) -> IvSelection:
    return IvSelection(n_ivs=_int_option(options, "ivs", DEFAULT_N_IVS, minimum=1))


def _av2(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.av2 import load_av2_sensor_log

    return load_av2_sensor_log(Path(path), _selection(options), progress)


def _l5kit(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.l5kit import AGENT_SELECTIONS, load_l5kit_scene

    agents = options.get("agents", "near")
    if agents not in AGENT_SELECTIONS:
        raise ValueError(f"scenario option agents must be one of {', '.join(AGENT_SELECTIONS)}, got {agents!r}")
    scene = _int_option(options, "scene", 0, minimum=0)
    return load_l5kit_scene(Path(path), scene, _selection(options), progress=progress, agent_selection=AGENT_SELECTIONS[agents])


def _av2_forecasting(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.av2_forecasting import load_av2_forecasting_scenario

    return load_av2_forecasting_scenario(Path(path), _selection(options), progress)


def _v2x_seq(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.v2x_seq import load_v2x_seq_scenario

    return load_v2x_seq_scenario(Path(path), options.get("scene"), progress)


def _deepaccident(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.deepaccident import available_scenarios, load_deepaccident_scenario

    if not options.get("scenario"):
        listing = ", ".join(available_scenarios(Path(path))) or "none found"
        raise ValueError(f"deepaccident: needs ?scenario=<scenario_type>/<scenario>; available under {path}: {listing}")
    return load_deepaccident_scenario(Path(path), options["scenario"], progress)


def _opv2v(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.opv2v import load_opv2v_scenario

    return load_opv2v_scenario(Path(path), progress)


def _v2v4real(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.opv2v import load_v2v4real_scenario

    return load_v2v4real_scenario(Path(path), progress)


def _ethucy(path: str, seed: int, options: dict[str, str], progress: ProgressFn) -> Scenario:
    from vehicle_agent.scenario.eth_ucy import load_eth_ucy

    return load_eth_ucy(Path(path), progress=progress)


SOURCES: dict[str, ScenarioSource] = {
    "builtin": ScenarioSource(
        "builtin",
        "builtin:urban[?ivs=K] - seeded procedural signalised intersection with K IVs (the default; K = 4); "
        "builtin:grid[?ivs=K&agents=N&rows=R&cols=C] - R x C grid of them (3 x 3) with K IVs and N other agents (40 per intersection)",
        _builtin,
        ("ivs", "agents", "rows", "cols"),
    ),
    "file": ScenarioSource("file", "file:<scene.npz> - a unified scenario written by a converter", _file),
    "av2": ScenarioSource(
        "av2",
        "av2:<log dir>[?ivs=K] - Argoverse 2 sensor log (annotations.feather + city_SE3_egovehicle.feather); "
        f"IVs: the recording vehicle + K-1 vehicles near it (default K={DEFAULT_N_IVS})",
        _av2,
        ("ivs",),
    ),
    "l5kit": ScenarioSource(
        "l5kit",
        "l5kit:<zarr dir>[?ivs=K&scene=S&agents=A] - Lyft L5 zarr scene (a .zarr group or a folder holding one); "
        f"IVs: the host vehicle + K-1 vehicles near it (default K={DEFAULT_N_IVS}, scene 0); agents: near (l5kit's 50 m "
        "filter, the default), stretches (also cut at l5kit's box jumps) or all",
        _l5kit,
        ("ivs", "scene", "agents"),
    ),
    "ethucy": ScenarioSource(
        "ethucy",
        "ethucy:<file.txt> - ETH/UCY pedestrian trajectories, pedestrians only and no IVs (for convert and predictor evaluation)",
        _ethucy,
    ),
    "av2-forecasting": ScenarioSource(
        "av2-forecasting",
        "av2-forecasting:<scenario_*.parquet or its dir>[?ivs=K] - Argoverse 2 motion-forecasting scenario (tracked, no boxes: "
        f"class-typical sizes); IVs: the AV + K-1 vehicles near it (default K={DEFAULT_N_IVS})",
        _av2_forecasting,
        ("ivs",),
    ),
    "v2x-seq": ScenarioSource(
        "v2x-seq",
        "v2x-seq:<cooperative-vehicle-infrastructure dir>[?scene=S] - V2X-Seq-TFD cooperative scene (three csv files per scene; "
        "scene required when there are several); IVs: the ego vehicle and the infrastructure, each replaying its own tracks",
        _v2x_seq,
        ("scene",),
    ),
    "deepaccident": ScenarioSource(
        "deepaccident",
        "deepaccident:<root>?scenario=<type>/<name> - DeepAccident V2X scenario (label .txt + calib .pkl); "
        "IVs: its five agents (four CAVs and the infrastructure)",
        _deepaccident,
        ("scenario",),
    ),
    "opv2v": ScenarioSource(
        "opv2v",
        "opv2v:<scenario dir> - OPV2V / V2XSet scenario (<cav id>/NNNNNN.yaml per agent); IVs: every CAV and roadside unit, "
        "views: the vehicles in each agent's yaml",
        _opv2v,
    ),
    "v2v4real": ScenarioSource(
        "v2v4real",
        "v2v4real:<scenario dir> - V2V4Real scenario (two CAV folders of NNNNNN.yaml); IVs: both CAVs, views: each CAV's own labels",
        _v2v4real,
    ),
}

DEFAULT_SCENARIO = "builtin:urban"


def split_spec(spec: str) -> tuple[ScenarioSource, str, dict[str, str]]:
    """(source, argument without options, options) of `spec`; ValueError naming what is wrong."""
    scheme, sep, argument = spec.partition(":")
    if not sep and spec.endswith(".npz"):
        scheme, argument = "file", spec
    source = SOURCES.get(scheme)
    if source is None or not argument:
        known = ", ".join(f"{name}:..." for name in SOURCES)
        raise ValueError(f"cannot resolve scenario {spec!r}; use one of {known}")
    if not source.options:
        return source, argument, {}
    argument, _, query = argument.partition("?")
    if not argument:
        raise ValueError(f"scenario {spec!r} names no path after {scheme}:")
    try:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True, strict_parsing=True) if query else []
    except ValueError:
        raise ValueError(f"scenario {spec!r}: options after '?' must read name=value&name=value") from None
    options: dict[str, str] = {}
    for name, value in pairs:
        if name not in source.options:
            raise ValueError(f"scenario {spec!r}: unknown option {name!r}; {scheme}: accepts {', '.join(source.options)}")
        if name in options:
            raise ValueError(f"scenario {spec!r}: option {name!r} is given twice")
        options[name] = value
    return source, argument, options


def spec_with_option(spec: str, name: str, value: int | str) -> str:
    """`spec` with option `name` set (e.g. convert's --ivs); ValueError if its scheme has no such option
    or the spec already sets it to another value."""
    source, argument, options = split_spec(spec)
    if name not in source.options:
        raise ValueError(
            f"scenario {spec!r}: the {source.scheme}: scheme takes no option {name!r}"
            + (f" (it accepts {', '.join(source.options)})" if source.options else "")
        )
    if name in options and options[name] != str(value):
        raise ValueError(f"scenario {spec!r} already sets {name}={options[name]}, which conflicts with {value}")
    options[name] = str(value)
    return f"{source.scheme}:{argument}?{urllib.parse.urlencode(options)}"


def resolve_scenario(spec: str, seed: int, progress: ProgressFn = silent) -> Scenario:
    """Load the scenario named by `spec` ("scheme:argument"; a bare .npz path means file:)."""
    source, argument, options = split_spec(spec)
    return source.load(argument, seed, options, progress)


def _int_option(options: dict[str, str], name: str, default: int, minimum: int) -> int:
    if name not in options:
        return default
    try:
        value = int(options[name])
    except ValueError:
        raise ValueError(f"scenario option {name} must be an integer, got {options[name]!r}") from None
    if value < minimum:
        raise ValueError(f"scenario option {name} must be at least {minimum}, got {value}")
    return value


def convert_scenario(spec: str, out: Path, n_ivs: int | None = None, seed: int = 0, progress: ProgressFn = silent) -> Scenario:
    """Resolve `spec` (with `n_ivs` IVs if given) and write it to `out` (.npz), never overwriting a file.

    The archive is written beside `out` under a temporary name and linked into place, so an
    interrupted conversion leaves no half-written `out` and a file that appeared meanwhile is kept.

    Raises:
        FileExistsError: `out` exists (checked before converting and again when writing).
        ValueError / FileNotFoundError: a bad spec, option or raw input (the message names it).
    """
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"output {out} must end in .npz (the unified scenario archive)")
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose another output file or remove it")
    if n_ivs is not None:
        spec = spec_with_option(spec, "ivs", n_ivs)
    scenario = resolve_scenario(spec, seed, lambda stage, done: progress(stage, 0.9 * done))
    progress(f"writing {out.name}", 0.9)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.stem}.{os.getpid()}.partial.npz")
    try:
        scenario.save(partial)
        try:
            os.link(partial, out)  # fails instead of replacing a file that exists by now
        except FileExistsError:
            raise
        except OSError:  # a file system without hard links: the earlier check has to do
            if out.exists():
                raise FileExistsError(str(out)) from None
            os.replace(partial, out)
    except FileExistsError:
        raise FileExistsError(f"{out} already exists; choose another output file or remove it") from None
    finally:
        partial.unlink(missing_ok=True)
    progress("done", 1.0)
    return scenario
