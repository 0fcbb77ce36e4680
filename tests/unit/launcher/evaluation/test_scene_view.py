"""The scene view's content (launcher/evaluation/scene_view.py) and its pictures
(scene_render.py): what is occluded for the IV and what it knows only from shares is drawn where
the scenario and the records say; animations and key frames read back with their frames."""

from __future__ import annotations

import json
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from launcher.evaluation.horizon_plot import fleet_mean, plot_ade_by_step
from launcher.evaluation.scene_render import (
    COLORS,
    KEY_FRAME_DPI,
    draw_frame,
    draw_legend,
    draw_road,
    new_figure,
    parse_frames,
    write_animation,
    write_key_frames,
)
from launcher.evaluation.scene_view import CATEGORY_S, VehicleView, box_corners, scenario_road
from vehicle_agent.config import AgentConfig, DetectorKind, PerceptionConfig
from vehicle_agent.scenario.model import NS_PER_S, ObjectClass, Scenario
from vehicle_agent.scenario.urban.layout import road_layout
from vehicle_agent.scenario.urban.scene import DEFAULT_LAYOUT
from vehicle_agent.transport.messages import ForecastRecord, encode_message
from vehicle_agent.transport.records import RecordWriter

T0_NS = 1_700_000_000 * NS_PER_S
N_FRAMES = 6
# The ego (IV 0) at the origin looks east: a truck 10 m ahead hides the car 20 m ahead; a
# pedestrian north of it is in plain sight; IV 5 stands west.
EGO, TRUCK, HIDDEN_CAR, PEDESTRIAN, OTHER_IV = 0, 1, 2, 3, 5
XY = {EGO: (0.0, 0.0), TRUCK: (10.0, 0.0), HIDDEN_CAR: (20.0, 0.0), PEDESTRIAN: (0.0, 12.0), OTHER_IV: (-20.0, 0.0)}
SIZES = {EGO: (4.5, 1.9, 1.5), TRUCK: (8.0, 2.6, 3.5), HIDDEN_CAR: (4.5, 1.9, 1.5), PEDESTRIAN: (0.6, 0.6, 1.8), OTHER_IV: (4.5, 1.9, 1.5)}
CAR, TRUCK_CLASS, WALKER = ObjectClass.CAR, ObjectClass.TRUCK, ObjectClass.PEDESTRIAN
CLASSES = {EGO: CAR, TRUCK: TRUCK_CLASS, HIDDEN_CAR: CAR, PEDESTRIAN: WALKER, OTHER_IV: CAR}


def _scenario() -> Scenario:
    ids = np.array(sorted(XY), dtype=np.int64)
    n = ids.size
    xy = np.array([XY[int(i)] for i in ids])
    position = np.zeros((N_FRAMES, n, 3))
    position[:, :, :2] = xy
    return Scenario(
        name="builtin:urban[:0.5s]",
        timestamps_ns=T0_NS + np.arange(N_FRAMES, dtype=np.int64) * (NS_PER_S // 10),
        object_ids=ids,
        object_class=np.array([CLASSES[int(i)].value for i in ids], dtype=np.int64),
        size_m=np.array([SIZES[int(i)] for i in ids], dtype=np.float64),
        position_m=position,
        yaw_rad=np.zeros((N_FRAMES, n)),
        velocity_mps=np.zeros((N_FRAMES, n, 2)),
        valid=np.ones((N_FRAMES, n), dtype=np.bool_),
        iv_ids=(EGO, OTHER_IV),
        road=road_layout(DEFAULT_LAYOUT),
    )


def _record(setting: str, tick: int, targets: list[int], category: list[int] | None = None) -> ForecastRecord:
    k, h = len(targets), 5
    state = np.array([XY[t] for t in targets], dtype=np.float64).reshape(k, 2)
    mean = state[:, None, :] + np.arange(1, h + 1)[None, :, None] * np.array([0.5, 0.0])
    gps_ns = T0_NS + tick * (NS_PER_S // 10)
    return ForecastRecord(
        vehicle="iv_0",
        setting=setting,
        tick=tick,
        gps_ns=gps_ns,
        frame_index=tick,
        prediction_time_ns=gps_ns,
        step_s=0.1,
        target_id=np.array(targets, dtype=np.int64),
        target_class=np.zeros(k, dtype=np.int8),
        size_m=np.ones((k, 3), dtype=np.float32),
        state_xy_m=state,
        yaw_rad=np.zeros(k, dtype=np.float32),
        mean_xy_m=mean.astype(np.float32),
        var_xy_m2=np.full((k, h, 2), 0.25, dtype=np.float32),
        frame_gps_ns=gps_ns,
        category=None if category is None else np.array(category, dtype=np.int8),
        index=tick,
    )


def _run_dir(tmp_path: Path, detector: DetectorKind = DetectorKind.GT_OCC) -> Path:
    """A run directory of one IV: its fused map holds the truck and pedestrian it sees (L) and,
    from tick 3 on, the hidden car a peer shared (S)."""
    run = tmp_path / "run"
    (run / "configs").mkdir(parents=True)
    (run / "collected").mkdir()
    _scenario().save(run / "scenario.npz")
    config = AgentConfig(
        run_id="t",
        vehicle_id="iv_0",
        object_id=EGO,
        scenario_path=str(run / "scenario.npz"),
        router_endpoint="-",
        peers=("iv_5",),
        perception=PerceptionConfig(detector=detector),
    )
    config.save(run / "configs" / "iv_0.json")
    (run / "metrics.json").write_text(json.dumps({"vehicles": {"iv_0": {}}}))
    writer = RecordWriter(run / "collected" / "iv_0.rec")
    for tick in range(N_FRAMES - 1):
        seen = [TRUCK, PEDESTRIAN]
        writer.append(encode_message(_record("individual", tick, seen)))
        shared = [HIDDEN_CAR] if tick >= 3 else []
        writer.append(encode_message(_record("fusion", tick, seen + shared, [0] * len(seen) + [CATEGORY_S] * len(shared))))
    writer.close()
    return run


def test_the_occluded_and_the_shared_only_agents_are_where_the_scenario_and_records_say(tmp_path: Path) -> None:
    view = VehicleView(_run_dir(tmp_path))
    assert len(view) == N_FRAMES - 1
    assert view.shared_only_counts().tolist() == [0, 0, 0, 1, 1]
    frame = view.frame(3)
    assert frame.time_s == pytest.approx(0.3)
    boxes = frame.boxes
    assert boxes["occluded"].object_id.tolist() == [HIDDEN_CAR]  # behind the truck: recomputed with the IV's own detector
    np.testing.assert_allclose(boxes["occluded"].xy_m, [XY[HIDDEN_CAR]])
    np.testing.assert_allclose(boxes["occluded"].corners_m[0].min(axis=0), [20.0 - 2.25, -0.95])
    assert sorted(boxes["detected"].object_id.tolist()) == [TRUCK, PEDESTRIAN]
    assert sorted(boxes["ground_truth"].object_id.tolist()) == [TRUCK, HIDDEN_CAR, PEDESTRIAN]  # IVs are drawn apart
    assert boxes["ego"].object_id.tolist() == [EGO] and boxes["iv"].object_id.tolist() == [OTHER_IV]
    shared = frame.forecasts["shared_only"]
    assert shared.target_id.tolist() == [HIDDEN_CAR]
    np.testing.assert_allclose(shared.state_xy_m, [XY[HIDDEN_CAR]])
    assert sorted(frame.forecasts["fused"].target_id.tolist()) == [TRUCK, PEDESTRIAN]
    assert frame.forecasts["forecast"].mean_xy_m.shape == (2, 5, 2)
    assert view.frame(0).forecasts["shared_only"].target_id.size == 0
    assert scenario_road(view.scenario) is not None and len(view.scenario.road.road_polygons_m) == 2  # type: ignore[union-attr]


def test_nothing_is_occluded_for_the_no_occlusion_detector(tmp_path: Path) -> None:
    frame = VehicleView(_run_dir(tmp_path, DetectorKind.GT)).frame(3)
    assert len(frame.boxes["occluded"]) == 0
    assert sorted(frame.boxes["detected"].object_id.tolist()) == [TRUCK, HIDDEN_CAR, PEDESTRIAN]


def test_draw_frame_draws_each_kind_from_the_frame(tmp_path: Path) -> None:
    frame = VehicleView(_run_dir(tmp_path)).frame(4)
    _, ax = new_figure()
    draw_road(ax, scenario_road(_scenario()))
    artists = draw_frame(ax, frame)
    (occluded,) = artists["occluded"]
    np.testing.assert_allclose(occluded.get_paths()[0].vertices[:4], frame.boxes["occluded"].corners_m[0])  # type: ignore[attr-defined]
    assert occluded.get_hatch() == "////"  # type: ignore[attr-defined]
    marker = artists["shared_only"][1]
    np.testing.assert_allclose(np.column_stack(marker.get_data()), [XY[HIDDEN_CAR]])  # type: ignore[attr-defined]
    assert to_rgb(marker.get_color()) == to_rgb(COLORS["shared_only"])  # type: ignore[attr-defined]
    ellipses = artists["ellipses"]
    assert len(ellipses) == 2  # fused L and S, each with its 2-sigma rings
    title = artists["title"][0].get_text()  # type: ignore[attr-defined]
    assert "t =   0.4 s" in title and "occluded: 1" in title and "(S): 1" in title


def test_a_key_frame_shows_the_shared_only_agent_in_its_colour_where_it_is(tmp_path: Path) -> None:
    view = VehicleView(_run_dir(tmp_path))
    paths = write_key_frames(view, tmp_path / "views")
    assert sorted(path.name for path in paths) == ["iv_0_middle.png", "iv_0_most_shared.png", "iv_0_start.png"]
    # Draw the most-shared frame again on the same figure layout to find the S node's pixel.
    fig, ax = new_figure(KEY_FRAME_DPI)
    draw_road(ax, view.road)
    draw_legend(ax)
    draw_frame(ax, view.frame(3))
    fig.canvas.draw()
    x_px, y_px = ax.transData.transform(XY[HIDDEN_CAR])
    image = np.asarray(Image.open(tmp_path / "views" / "iv_0_most_shared.png").convert("RGB"), dtype=np.float64) / 255.0
    assert image.shape[:2] == (round(fig.get_figheight() * KEY_FRAME_DPI), round(fig.get_figwidth() * KEY_FRAME_DPI))
    row, col = round(image.shape[0] - y_px), round(x_px)
    np.testing.assert_allclose(image[row, col], to_rgb(COLORS["shared_only"]), atol=0.03)
    start = np.asarray(Image.open(tmp_path / "views" / "iv_0_start.png").convert("RGB"), dtype=np.float64) / 255.0
    assert not np.allclose(start[row, col], to_rgb(COLORS["shared_only"]), atol=0.1)  # no S node at tick 0


def test_animations_read_back_with_their_frames(tmp_path: Path) -> None:
    view = VehicleView(_run_dir(tmp_path))
    done: list[int] = []
    gif = write_animation(view, tmp_path / "v.gif", parse_frames("1:4", len(view)), 10, progress=done.append)
    assert done == [1, 2, 3]
    with Image.open(gif) as image:
        assert image.n_frames == 3 and image.size == (640, 640)
    mp4 = write_animation(view, tmp_path / "v.mp4", parse_frames(None, len(view)), 10)
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    assert tuple(meta["size"]) == (640, 640)
    assert sum(1 for _ in reader) == len(view)
    with pytest.raises(ValueError, match=r"\.mp4 or \.gif"):
        write_animation(view, tmp_path / "v.avi", range(1), 10)


@pytest.mark.parametrize(("spec", "expected"), [(None, [0, 1, 2, 3, 4]), ("1:3", [1, 2]), (":2", [0, 1]), ("-2:", [3, 4])])
def test_parse_frames(spec: str | None, expected: list[int]) -> None:
    assert list(parse_frames(spec, 5)) == expected


@pytest.mark.parametrize("spec", ["3", "a:b", "4:2", "1:2:3"])
def test_parse_frames_refuses_bad_or_empty_ranges(spec: str) -> None:
    with pytest.raises(ValueError, match="--frames"):
        parse_frames(spec, 5)


def test_an_unknown_vehicle_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"no vehicle 'iv_9'.*iv_0"):
        VehicleView(_run_dir(tmp_path), "iv_9")


def test_box_corners_rotate_with_the_heading() -> None:
    corners = box_corners(np.array([[1.0, 2.0]]), np.array([[4.0, 2.0, 1.0]]), np.array([np.pi / 2]))
    np.testing.assert_allclose(corners[0], [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)


def test_ade_by_step_plot_means_the_vehicles_that_scored_each_step(tmp_path: Path) -> None:
    curves = {"a": np.array([1.0, 2.0, np.nan]), "b": np.array([3.0, 4.0, 5.0])}
    np.testing.assert_allclose(fleet_mean(curves), [2.0, 3.0, 5.0])
    settings = {"individual": {"ade_by_step_m": [1.0, None]}, "fusion": {"ade_by_step_m": [0.5, 0.7]}}
    metrics = {"vehicles": {vehicle: {"settings": settings} for vehicle in "ab"}}
    assert plot_ade_by_step(metrics, tmp_path / "ade.png", 0.1)
    with Image.open(tmp_path / "ade.png") as image:
        assert image.size == (600, 400)
    assert not plot_ade_by_step({"vehicles": {"a": {"settings": {}}}}, tmp_path / "none.png", 0.1)
    assert not (tmp_path / "none.png").exists()


def test_scoring_writes_the_pictures_and_a_failed_picture_is_a_warning(tmp_path: Path) -> None:
    from launcher.scoring import FinishedRun, write_pictures
    from vehicle_agent.config import RunMode

    run_dir = _run_dir(tmp_path)
    config = AgentConfig.load(run_dir / "configs" / "iv_0.json")
    run = FinishedRun(run_dir, Scenario.load(run_dir / "scenario.npz"), [config], {}, 0, RunMode.LOCKSTEP, {})
    metrics = {"vehicles": {"iv_0": {"settings": {"individual": {"ade_by_step_m": [0.1, 0.2]}}}}}
    assert write_pictures(run, metrics) == []
    assert sorted(path.name for path in (run_dir / "views").iterdir()) == ["iv_0_middle.png", "iv_0_most_shared.png", "iv_0_start.png"]
    assert (run_dir / "ade_by_step.png").is_file()
    (run_dir / "collected" / "iv_0.rec").write_bytes(b"")  # no records: nothing to draw
    (warning,) = write_pictures(run, metrics)
    assert warning.startswith("scene key frames (views/) not written: ValueError: iv_0 has no forecast records")
