"""Scoring a finished run from what the collector stored: metrics.json, metrics.md and the plots.

`score_run` reads every vehicle's collected records (`<run dir>/collected/<vehicle>.rec`),
scores its forecasts per setting against the scenario's ground truth, pools the channel samples
of the agents' final records, checks them against the channel model when the run had one, and
writes the reports and plots. `merge_profile_runs` joins the runs of one scenario under several
channel profiles (paper Table 6). Orchestration (processes, clock, barrier) is launcher/run.py.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from launcher.evaluation.evaluate import EvaluationConfig, evaluate_forecast_records, load_vehicle_outputs, tracking_entry
from launcher.evaluation.horizon_plot import ADE_BY_STEP_FILE, plot_ade_by_step
from launcher.evaluation.plots import RUNTIME_BOXPLOT_FILE, plot_runtime_boxplot
from launcher.evaluation.report import write_reports
from launcher.evaluation.scene_render import VIEWS_DIR, write_key_frames
from launcher.evaluation.scene_view import VehicleView
from launcher.lifecycle import (
    VEHICLE_DIED,
    VEHICLE_FINISHED,
    VEHICLE_LEFT,
    VEHICLE_NO_FINAL_RECORD,
    Departure,
    RunStatus,
    read_launcher_log,
)
from netem.channel import NO_CHANNEL, make_channel
from netem.params import ChannelParams
from netem.plots import (
    DELAY_BY_SIZE_CLASS_FILE,
    DELAY_VS_SIZE_FILE,
    PACKET_SIZES_FILE,
    plot_delay_by_size_class,
    plot_delay_vs_size,
    plot_packet_sizes,
)
from netem.validation import compare_with_model
from vehicle_agent.config import AgentConfig, DetectorKind, RunMode
from vehicle_agent.scenario.model import Scenario
from vehicle_agent.transport.keys import COLLECTOR_NAME
from vehicle_agent.transport.messages import DoneRecord

SETTING_ORDER = ("individual", "fusion", "fusion_delay", "fusion_delay_drop", "fusion_L_ego", "fusion_L_fused", "fusion_S")
# The fused setting of a run under a paper channel profile is also reported under its Table 6 name.
NETEM_SETTING = {"paper-delay": "fusion_delay", "paper-delay-drop": "fusion_delay_drop"}
# Per-vehicle arrays of the agents' final records that the channel report and plots pool.
CHANNEL_COLUMNS = {
    "sent_bytes": np.int32,
    "channel_size_bytes": np.int32,
    "channel_delay_ms": np.float64,
    "channel_dropped": bool,
    "channel_out_of_range": bool,
}


class IncompleteRun(RuntimeError):
    """The collected records cannot be scored (a vehicle's final record is missing or not its own)."""


# The per-vehicle entries that only an agent's final record holds (None for a vehicle without one).
FINAL_RECORD_ENTRIES = (
    "packets",
    "runtime_ms",
    "collaboration",
    "tracking",
    "callback_errors",
    "records_resent",
    "rss_mb",
    "cpu_s",
    "cpu_run_s",
    "deadlines",
    "clock",
)


@dataclasses.dataclass(frozen=True)
class FinishedRun:
    """What scoring needs of a run whose processes have all exited."""

    run_dir: Path
    scenario: Scenario
    configs: list[AgentConfig]
    pids: dict[str, int]  # the launcher's own record of each process it started
    seed: int
    mode: RunMode
    timing: dict[str, float]
    status: RunStatus = RunStatus.COMPLETE
    departures: dict[str, Departure] = dataclasses.field(default_factory=dict)  # vehicles that died during the run
    restarts: dict[str, int] = dataclasses.field(default_factory=dict)  # vehicles started again after they died, how often
    require_final_records: bool = True  # False (rescoring): a vehicle without a final record is scored and marked, not refused
    lifetimes: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)  # vehicle -> {join_s, leave_s} (launcher/lifetimes.py)
    left: frozenset[str] = frozenset()  # vehicles stopped at the end of their lifetime


def score_run(run: FinishedRun, evaluation: EvaluationConfig, channel_params: ChannelParams | None) -> dict[str, Any]:
    """Score `run`, write metrics.json, metrics.md and the plots into its directory, return the metrics.
    channel_params: the run's one channel model, checked against what its packets met (None: no check)."""
    metrics, runtime_samples, channel_samples = _score_vehicles(run, evaluation)
    pooled = {  # the vehicles with a final record (the others have no channel samples)
        key: np.concatenate([np.zeros(0, dtype)] + [s[key] for s in channel_samples.values()]).astype(dtype, copy=False)
        for key, dtype in CHANNEL_COLUMNS.items()
    }
    metrics["channel"] = _channel_report(run.configs, pooled, channel_params)
    metrics["warnings"] += write_pictures(run, metrics)
    write_reports(metrics, run.run_dir)
    plot_runtime_boxplot(runtime_samples, run.run_dir / RUNTIME_BOXPLOT_FILE)
    budgets = {config.vehicle_id: config.link.max_packet_bytes for config in run.configs}
    channel_ran = any(config.link.channel_profile != NO_CHANNEL for config in run.configs)
    _plot_channel(run.run_dir, channel_samples, pooled, channel_params, budgets, channel_ran)
    return metrics


def write_pictures(run: FinishedRun, metrics: dict[str, Any]) -> list[str]:
    """ade_by_step.png and the first vehicle's scene key frames (views/); a picture that cannot
    be drawn is a warning of the run (returned), never a failed scoring."""
    warnings = []
    step_s = run.configs[0].prediction.step_s if run.configs else None
    try:
        plot_ade_by_step(metrics, run.run_dir / ADE_BY_STEP_FILE, step_s)
    except Exception as error:  # noqa: BLE001 -- pictures never cost a run its scores
        warnings.append(f"{ADE_BY_STEP_FILE} not written: {type(error).__name__}: {error}")
    if run.configs:
        try:
            write_key_frames(VehicleView(run.run_dir, run.configs[0].vehicle_id, scenario=run.scenario), run.run_dir / VIEWS_DIR)
        except Exception as error:  # noqa: BLE001 -- pictures never cost a run its scores
            warnings.append(f"scene key frames ({VIEWS_DIR}/) not written: {type(error).__name__}: {error}")
    return warnings


def _score_vehicles(
    run: FinishedRun, evaluation: EvaluationConfig
) -> tuple[dict[str, Any], dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    vehicles: dict[str, Any] = {}
    runtime_samples: dict[str, Any] = {}
    channel_samples: dict[str, dict[str, np.ndarray]] = {}
    for config in run.configs:
        outputs = load_vehicle_outputs(run.run_dir / "collected" / f"{config.vehicle_id}.rec")
        departure = run.departures.get(config.vehicle_id)
        if outputs.done is None:
            if departure is None and run.require_final_records:
                raise IncompleteRun(f"the collector has no final statistics of {config.vehicle_id}; see {run.run_dir / 'logs'}")
            status = VEHICLE_DIED if departure is not None else VEHICLE_NO_FINAL_RECORD
            pid = run.pids.get(config.vehicle_id)
        else:
            status, pid = VEHICLE_LEFT if config.vehicle_id in run.left else VEHICLE_FINISHED, outputs.done.pid
            started = run.pids.get(config.vehicle_id)
            if (started is not None and pid != started) or pid == os.getpid():
                raise IncompleteRun(f"{config.vehicle_id} reported pid {pid}, but the launcher started pid {started}")
        scored: dict[str, Any] = {}
        for records in outputs.forecasts.values():
            scored |= evaluate_forecast_records(run.scenario, config.object_id, records, config.evaluation_range_m, evaluation)
        settings = {name: scored[name].to_json() for name in sorted(scored, key=setting_order)}
        alias = NETEM_SETTING.get(config.link.channel_profile)
        if alias is not None and "fusion" in settings:
            settings[alias] = settings["fusion"]  # paper Table 6: the fused map under this channel
        entry: dict[str, Any] = {
            "pid": pid,
            "object_id": config.object_id,
            "status": status,  # finished, died (scored on its records until its death) or no_final_record
            "forecast_records": sum(len(records) for records in outputs.forecasts.values()),  # every life of it
            "restarts": run.restarts.get(config.vehicle_id, 0),  # processes started after it died (--restart)
            # its lifetime in scenario time: scored on the records of its cycles then
            **{key: run.lifetimes[config.vehicle_id][key] for key in ("join_s", "leave_s") if config.vehicle_id in run.lifetimes},
            "settings": settings,
            "cycle": _cycle_entry(config),
            "perception": perception_entry(config, run.scenario),
        }
        if departure is not None:
            entry["departure"] = departure.to_json()
        done = outputs.done
        if done is None:
            vehicles[config.vehicle_id] = entry | dict.fromkeys(FINAL_RECORD_ENTRIES)
            continue
        vehicles[config.vehicle_id] = entry | {
            "packets": done.packets,
            "runtime_ms": done.runtime_ms,
            "collaboration": done.collaboration,
            "tracking": tracking_entry(done),
            "callback_errors": done.callback_errors,  # exceptions caught in the agent's Zenoh callbacks
            "records_resent": done.records_resent,  # forecast records sent again for want of a receipt (a collector restart)
            "rss_mb": done.rss_mb,  # the agent's peak RSS (None from an agent that did not report it)
            "cpu_s": done.cpu_s,  # the agent's CPU time, every thread (None from an agent that did not report it)
            "cpu_run_s": done.cpu_run_s,  # of it: from the run clock's start on (its start-up left out)
            "deadlines": done.deadlines,  # {frames, missed, lag_ms_p95}; None from an agent that did not report it
            "clock": done.clock,  # the sync model and its error over the run
        }
        channel_samples[config.vehicle_id] = {key: _done_array(done, key, dtype) for key, dtype in CHANNEL_COLUMNS.items()}
        runtime_samples[config.vehicle_id] = {
            "individual": _done_array(done, "individual_runtime_ms", np.float64),
            "collaborative": _done_array(done, "collaborative_runtime_ms", np.float64),
            "collaborative_kernel_wait": _done_array(done, "collaborative_kernel_wait_ms", np.float64),
        }
    metrics = {
        "scenario": run.scenario.name,
        "seed": run.seed,
        "mode": run.mode.value,
        "run_dir": str(run.run_dir),
        "evaluation": dataclasses.asdict(evaluation),
        "timing": run.timing,
        "status": run.status.value,
        "departures": {vehicle: departure.to_json() for vehicle, departure in sorted(run.departures.items())},
        "vehicles": vehicles,
        "warnings": lifecycle_warnings(run, vehicles) + deadline_warnings(vehicles) + sequence_gap_warnings(vehicles),
    }
    return metrics, runtime_samples, channel_samples


def perception_entry(config: AgentConfig, scenario: Scenario) -> dict[str, Any]:
    """What the vehicle perceived with: its detector, and where what it saw came from."""
    detector = config.perception.detector
    if detector is DetectorKind.DATASET and scenario.views is not None:
        visibility = scenario.views.source
    elif detector is DetectorKind.REPLAY:
        visibility = "a detection file (perception.replay.path)"
    elif detector is DetectorKind.GT:
        visibility = "every box in range (no occlusion)"
    else:
        visibility = "ray casting on the scenario's boxes (occlusion score at most perception.occlusion_threshold)"
    return {"detector": detector.value, "range_m": config.perception.range_m, "visibility": visibility}


def lifecycle_warnings(run: FinishedRun, vehicles: dict[str, Any]) -> list[str]:
    """How the run ended, when not as planned, and one line per vehicle that has no final record."""
    warnings = []
    if run.status is RunStatus.INTERRUPTED:
        warnings.append(f"interrupted after {run.timing.get('sim_s', 0.0):.1f} s of the scenario: scored what was collected until then")
    elif run.status is RunStatus.ABORTED:
        warnings.append("aborted at the first vehicle that died (--on-failure abort): scored what was collected until then")
    for vehicle_id, entry in vehicles.items():
        if entry["status"] == VEHICLE_DIED:
            departure = entry["departure"]
            warnings.append(
                f"{vehicle_id} died {departure['after_s']:.1f} s into the run ({departure['reason']}): scored on its "
                f"{entry['forecast_records']} forecast records until then; it has no packet, runtime or tracking figures"
            )
        elif entry["status"] == VEHICLE_NO_FINAL_RECORD:
            warnings.append(f"{vehicle_id} has no final record: scored on its {entry['forecast_records']} forecast records")
    return warnings


MISSED_FRAMES_WARNING = 0.01  # a vehicle that missed more than this fraction of its frames is named in the run summary


def deadline_warnings(vehicles: dict[str, Any]) -> list[str]:
    """One line per vehicle that missed more than MISSED_FRAMES_WARNING of its frames' deadlines."""
    warnings = []
    for vehicle_id, entry in vehicles.items():
        deadlines = entry.get("deadlines") or {}
        frames, missed = int(deadlines.get("frames", 0)), int(deadlines.get("missed", 0))
        if frames and missed / frames > MISSED_FRAMES_WARNING:
            warnings.append(
                f"{vehicle_id} missed {missed} of {frames} frame deadlines ({missed / frames:.1%}; cycle start lag p95 "
                f"{deadlines.get('lag_ms_p95', 0.0):.1f} ms): its cycles overran the next frame"
            )
    return warnings


SEQUENCE_GAPS_WARNING = 0.01  # a vehicle that never got more than this fraction of its peers' packets is named


def sequence_gap_warnings(vehicles: dict[str, Any]) -> list[str]:
    """One line per vehicle that never got more than SEQUENCE_GAPS_WARNING of its peers' packets
    (the numbers skipped in their sequences: lost before its receive checks)."""
    warnings = []
    for vehicle_id, entry in vehicles.items():
        packets = entry.get("packets") or {}
        gaps, received = int(packets.get("sequence_gaps", 0)), int(packets.get("received", 0))
        if gaps and gaps / (gaps + received) > SEQUENCE_GAPS_WARNING:
            warnings.append(
                f"{vehicle_id} never got {gaps} of its peers' packets ({gaps / (gaps + received):.1%}, gaps in their sequence "
                "numbers): lost on the way (a partition, a host's link, a full link queue in realtime on a machine that cannot "
                "keep up, the router's --sender-rate-cap on a loaded machine) or refused before the replay check"
            )
    return warnings


def _cycle_entry(config: AgentConfig) -> dict[str, Any]:
    """The vehicle's phase and latency model in force (vehicle_agent/schedule.py)."""
    median_ms, sigma = config.cycle.latency_ms
    return {"rate_hz": config.cycle_rate_hz, "phase_s": config.cycle.phase_s, "latency_median_ms": median_ms, "latency_sigma": sigma}


def _channel_report(configs: list[AgentConfig], pooled: dict[str, np.ndarray], params: ChannelParams | None) -> dict[str, Any]:
    """The run's channel profiles, what happened to its packets, and against a single model its delays and drops."""
    report: dict[str, Any] = {"profiles": sorted({config.link.channel_profile for config in configs})}
    report["packets"] = int(pooled["channel_size_bytes"].size)
    report["delivered"] = int((pooled["channel_delay_ms"] >= 0).sum())
    report["dropped"] = int(pooled["channel_dropped"].sum())
    report["out_of_range"] = int(pooled["channel_out_of_range"].sum())
    if params is not None:
        # Range losses are not part of the delay/drop model: compare what reached the model's draws.
        report["model_check"] = compare_with_model(
            pooled["channel_size_bytes"],
            pooled["channel_delay_ms"],
            pooled["channel_dropped"],
            params,
            out_of_range=pooled["channel_out_of_range"],
        )
    return report


def _plot_channel(
    run_dir: Path,
    samples: dict[str, dict[str, np.ndarray]],
    pooled: dict[str, np.ndarray],
    params: ChannelParams | None,
    budgets: dict[str, int],
    channel_ran: bool,
) -> None:
    """The packet sizes against each budget, and the delay plots when a channel model ran (without
    one every delay is 0: a stale plot of an earlier scoring is removed)."""
    plot_packet_sizes({vehicle: s["sent_bytes"] for vehicle, s in samples.items()}, run_dir / PACKET_SIZES_FILE, budgets)
    if not channel_ran:
        for name in (DELAY_VS_SIZE_FILE, DELAY_BY_SIZE_CLASS_FILE):
            (run_dir / name).unlink(missing_ok=True)
        return
    delivered = pooled["channel_delay_ms"] >= 0
    sizes, delays = pooled["channel_size_bytes"][delivered], pooled["channel_delay_ms"][delivered]
    plot_delay_vs_size(sizes, delays, run_dir / DELAY_VS_SIZE_FILE, params)  # params: the model's lines
    plot_delay_by_size_class(sizes, delays, run_dir / DELAY_BY_SIZE_CLASS_FILE, params)


def merge_profile_runs(
    runs: dict[str, dict[str, Any]], profiles: list[str], base: Path, names: dict[str, str] | None = None
) -> dict[str, Any]:
    """The metrics of one scenario run once per channel profile (in `profiles` order), merged: per
    vehicle the first run's entry (its packets and runtimes) with every other run's fused setting
    added under its Table 6 name (`fusion_delay`, `fusion_delay_drop`, or `fusion@<name>`, the
    profile's name from `names`, e.g. a profile file's `name`, else the profile as given), and
    `runs` naming each run's directory; written to `base` as metrics.json and metrics.md."""
    names = names or {}
    first = runs[profiles[0]]
    merged = {**first, "run_dir": str(base), "runs": {profile: metrics["run_dir"] for profile, metrics in runs.items()}}
    merged["channel"] = {profile: metrics.get("channel") for profile, metrics in runs.items()}
    merged["warnings"] = [f"{names.get(p, p)}: {w}" for p in profiles for w in runs[p].get("warnings", [])]
    merged["vehicles"] = {}
    for vehicle_id, entry in first["vehicles"].items():
        settings = dict(entry["settings"])
        for profile, metrics in runs.items():
            fused = metrics["vehicles"].get(vehicle_id, {}).get("settings", {}).get("fusion")
            if fused is not None:
                name = names.get(profile, profile)
                settings[NETEM_SETTING.get(profile, "fusion" if profile == "none" else f"fusion@{name}")] = fused
        merged["vehicles"][vehicle_id] = {**entry, "settings": {name: settings[name] for name in sorted(settings, key=setting_order)}}
    write_reports(merged, base)
    return merged


def setting_order(name: str) -> tuple[int, str]:
    """Sort key of setting names: the paper's settings in SETTING_ORDER, any other after them by name."""
    return (SETTING_ORDER.index(name) if name in SETTING_ORDER else len(SETTING_ORDER), name)


def _done_array(done: DoneRecord, name: str, dtype: Any) -> np.ndarray:
    """One per-event column of a final record (empty where the agent did not report it)."""
    values = getattr(done, name)
    return np.asarray(values if values is not None else np.zeros(0), dtype=dtype)


def _rescore_comparison(base: Path, subs: list[Path], iou_threshold: float | None) -> dict[str, Any]:
    """A comparison of channel profiles (`--netem a,b,c`): each profile's run scored again, in the
    order they ran, and merged as the launcher merges them."""
    ordered = sorted(subs, key=lambda sub: read_launcher_log(sub).started_t_wall)
    runs: dict[str, dict[str, Any]] = {}
    names: dict[str, str] = {}
    for sub in ordered:
        metrics = rescore_run_dir(sub, iou_threshold)
        configs = [AgentConfig.load(path) for path in sorted((sub / "configs").glob("*.json")) if path.stem != COLLECTOR_NAME]
        profiles = sorted({config.link.channel_profile for config in configs})
        if len(profiles) != 1:
            raise ValueError(f"{sub} is a run of several channel profiles {profiles}: not one profile of a comparison")
        runs[profiles[0]] = metrics
        names[profiles[0]] = make_channel(profiles[0], int(metrics["seed"])).name
    return merge_profile_runs(runs, list(runs), base, names)


def rescore_run_dir(run_dir: Path, iou_threshold: float | None = None) -> dict[str, Any]:
    """Score the run in `run_dir` again from its collected records (`launch-scenario score`):
    complete, interrupted or killed, as its launcher log tells. A vehicle without a final record
    is scored on the forecast records it sent and marked; nothing else of the directory changes
    but the reports and plots. ValueError names what makes the directory unscorable."""
    run_dir = Path(run_dir)
    if not (run_dir / "logs").is_dir():
        subs = sorted(sub for sub in run_dir.iterdir() if (sub / "logs" / "launcher.log").is_file())
        if subs:
            return _rescore_comparison(run_dir, subs, iou_threshold)
    logged = read_launcher_log(run_dir)
    scenario_path = run_dir / "scenario.npz"
    if not scenario_path.is_file():
        raise ValueError(f"{run_dir} has no scenario.npz: the run stopped before its scenario was written")
    missing = [vehicle for vehicle in logged.vehicles if not (run_dir / "configs" / f"{vehicle}.json").is_file()]
    if missing:
        raise ValueError(f"{run_dir}/configs has no config of {missing}: the run stopped before its agents started")
    configs = [AgentConfig.load(run_dir / "configs" / f"{vehicle}.json") for vehicle in logged.vehicles]
    evaluation = EvaluationConfig(**logged.evaluation)
    if iou_threshold is not None:
        evaluation = dataclasses.replace(evaluation, iou_threshold=iou_threshold)
    profiles = sorted({config.link.channel_profile for config in configs})
    params = make_channel(profiles[0], logged.seed).params if len(profiles) == 1 and profiles[0] != "none" else None
    run = FinishedRun(
        run_dir,
        Scenario.load(scenario_path),
        configs,
        logged.pids,
        logged.seed,
        RunMode(logged.mode),
        logged.timing,
        status=logged.status,
        departures=logged.departures,
        restarts=logged.restarts,
        require_final_records=False,
        lifetimes=logged.lifetimes,
        left=frozenset(logged.left),
    )
    return score_run(run, evaluation, params)
