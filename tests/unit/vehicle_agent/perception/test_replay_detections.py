"""Replayed detection files: CSV and npz parsing, per-frame serving, score and range filters,
and a clear error for every kind of bad file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vehicle_agent.perception.detections import UNKNOWN_ID
from vehicle_agent.perception.replay_detections import DetectionFileError, ReplayDetector, load_detection_table, save_detection_table_csv
from vehicle_agent.scenario.model import ObjectClass

TIMESTAMPS_NS = np.arange(4, dtype=np.int64) * 100_000_000 + 1_700_000_000_000_000_000
HEADER = "frame,x_m,y_m,yaw_rad,length_m,width_m,height_m,class,score"


def _csv(tmp_path: Path, *lines: str, name: str = "dets.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_rows_are_grouped_by_frame_in_any_order(tmp_path: Path) -> None:
    path = _csv(
        tmp_path,
        "# produced offline by a detector",
        HEADER,
        "2,5.0,1.0,0.5,4.5,1.9,1.5,car,0.9",
        "0,1.0,2.0,0.0,0.6,0.6,1.8,Pedestrian,0.6",
        "",
        "2,7.0,-1.0,1.0,10.0,2.5,3.2,3,0.8",
    )
    table = load_detection_table(path, TIMESTAMPS_NS)
    assert len(table) == 3 and table.n_frames == 4
    assert table.frame.tolist() == [0, 2, 2]
    assert table.object_class.tolist() == [ObjectClass.PEDESTRIAN, ObjectClass.CAR, ObjectClass.BUS]
    rows = table.rows(2)
    np.testing.assert_array_equal(table.xy_m[rows], [[5.0, 1.0], [7.0, -1.0]])
    np.testing.assert_array_equal(table.size_m[rows], [[4.5, 1.9, 1.5], [10.0, 2.5, 3.2]])
    assert table.rows(1) == slice(1, 1) and table.rows(3) == slice(3, 3)


def test_timestamp_column_maps_onto_frames(tmp_path: Path) -> None:
    stamp = int(TIMESTAMPS_NS[3])  # beyond float64 precision: parsed exactly
    path = _csv(
        tmp_path, "timestamp_ns,x_m,y_m,yaw_rad,length_m,width_m,height_m,class,score,extra", f"{stamp},1,2,0,4,2,1.5,van,1.0,ignored"
    )
    table = load_detection_table(path, TIMESTAMPS_NS)
    assert table.frame.tolist() == [3] and table.object_class.tolist() == [ObjectClass.VAN]


def test_npz_with_integer_classes(tmp_path: Path) -> None:
    path = tmp_path / "dets.npz"
    np.savez(
        path,
        frame=np.array([1, 0]),
        x_m=np.array([1.0, 2.0]),
        y_m=np.array([0.0, 0.0]),
        yaw_rad=np.zeros(2),
        length_m=np.full(2, 4.0),
        width_m=np.full(2, 2.0),
        height_m=np.full(2, 1.5),
        score=np.array([0.7, 0.4]),
        **{"class": np.array([0, 4])},
    )
    table = load_detection_table(path, TIMESTAMPS_NS)
    assert table.frame.tolist() == [0, 1] and table.object_class.tolist() == [ObjectClass.CYCLIST, ObjectClass.CAR]
    np.testing.assert_array_equal(table.score, [0.4, 0.7])


def test_npz_with_class_names_and_float_frames(tmp_path: Path) -> None:
    path = tmp_path / "dets.npz"
    np.savez(
        path,
        frame=np.array([2.0]),
        x_m=np.array([1.0]),
        y_m=np.array([0.0]),
        yaw_rad=np.zeros(1),
        length_m=np.ones(1),
        width_m=np.ones(1),
        height_m=np.ones(1),
        score=np.ones(1),
        **{"class": np.array(["truck"])},
    )
    assert load_detection_table(path, TIMESTAMPS_NS).object_class.tolist() == [ObjectClass.TRUCK]


def test_header_only_file_has_no_detections(tmp_path: Path) -> None:
    table = load_detection_table(_csv(tmp_path, HEADER), TIMESTAMPS_NS)
    assert len(table) == 0
    detector = ReplayDetector(table, 0.5, 50.0)
    assert len(detector.detect(0, np.zeros(2))) == 0


def test_detector_filters_by_score_and_range_and_hides_ids(tmp_path: Path) -> None:
    path = _csv(
        tmp_path,
        HEADER,
        "1,10.0,0.0,0.0,4.5,1.9,1.5,car,0.49",  # below the score threshold
        "1,10.0,1.0,0.0,4.5,1.9,1.5,car,0.5",  # at the threshold: kept
        "1,70.0,0.0,0.0,4.5,1.9,1.5,car,0.99",  # beyond 50 m of the ego
        "0,1.0,0.0,0.0,4.5,1.9,1.5,car,0.99",  # another frame
    )
    detector = ReplayDetector(load_detection_table(path, TIMESTAMPS_NS), min_score=0.5, perception_range_m=50.0)
    detections = detector.detect(1, np.array([5.0, 0.0]))
    np.testing.assert_array_equal(detections.xy_m, [[10.0, 1.0]])
    assert detections.object_id.tolist() == [UNKNOWN_ID] and np.isnan(detections.occlusion).all()
    assert len(ReplayDetector(detector.table, 0.0, 100.0).detect(1, np.zeros(2))) == 3


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    n = 25
    frame = rng.integers(0, 4, n)
    xy, yaw = rng.normal(size=(n, 2)) * 20, rng.uniform(-3, 3, n)
    size, classes, score = rng.uniform(0.5, 10, (n, 3)), rng.integers(0, 6, n), rng.uniform(0, 1, n)
    path = tmp_path / "round.csv"
    save_detection_table_csv(path, frame, xy, yaw, size, classes, score)
    table = load_detection_table(path, TIMESTAMPS_NS)
    order = np.argsort(frame, kind="stable")
    np.testing.assert_array_equal(table.xy_m, xy[order])
    np.testing.assert_array_equal(table.object_class, classes[order])
    np.testing.assert_array_equal(table.score, score[order])


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        ((), "is empty"),
        (("frame,x_m,y_m,yaw_rad,length_m,width_m,height_m,score", "0,1,1,0,1,1,1,0.5"), r"missing columns \['class'\]"),
        (
            ("x_m,y_m,yaw_rad,length_m,width_m,height_m,class,score", "1,1,0,1,1,1,car,0.5"),
            "exactly one of the columns frame, timestamp_ns",
        ),
        (("frame,timestamp_ns,x_m,y_m,yaw_rad,length_m,width_m,height_m,class,score",), "exactly one of the columns"),
        ((HEADER, "0,1,1,0,1,1,1,car,0.5", "0,abc,1,0,1,1,1,car,0.5"), r"line 3: column 'x_m' value 'abc' is not a number"),
        ((HEADER, "0.5,1,1,0,1,1,1,car,0.5"), r"line 2: column 'frame' value '0.5' is not an integer"),
        ((HEADER, "0,nan,1,0,1,1,1,car,0.5"), r"line 2: column 'x_m' value nan is not finite"),
        ((HEADER, "0,1,1,0,1,1"), r"line 2: 6 values for 9 columns"),
        ((HEADER, "0,1,1,0,0,1,1,car,0.5"), "line 2: box sizes must be positive"),
        ((HEADER, "0,1,1,0,1,1,1,car,1.5"), r"line 2: score 1.5 is outside \[0, 1\]"),
        ((HEADER, "0,1,1,0,1,1,1,tractor,0.5"), "line 2: unknown class 'tractor'; known classes: car"),
        ((HEADER, "0,1,1,0,1,1,1,9,0.5"), "line 2: class value 9 is not an ObjectClass value"),
        ((HEADER, "4,1,1,0,1,1,1,car,0.5"), r"line 2: frame 4 is outside the scenario's frames 0\.\.3"),
        ((HEADER, "-1,1,1,0,1,1,1,car,0.5"), "frame -1 is outside"),
        (
            ("timestamp_ns,x_m,y_m,yaw_rad,length_m,width_m,height_m,class,score", "1700000000000000001,1,1,0,1,1,1,car,0.5"),
            "timestamp_ns 1700000000000000001 is not the time of any scenario frame",
        ),
        (("frame,frame,x_m",), "duplicate column names"),
    ],
    ids=[
        "empty",
        "missing-class",
        "no-frame-column",
        "both-frame-columns",
        "not-a-number",
        "fractional-frame",
        "nan",
        "ragged-row",
        "zero-size",
        "score-above-one",
        "unknown-class-name",
        "unknown-class-value",
        "frame-too-large",
        "negative-frame",
        "timestamp-off-grid",
        "duplicate-columns",
    ],
)
def test_bad_csv_files_fail_with_the_file_line_and_column(tmp_path: Path, lines: tuple[str, ...], message: str) -> None:
    path = _csv(tmp_path, *lines)
    with pytest.raises(DetectionFileError, match=message) as error:
        load_detection_table(path, TIMESTAMPS_NS)
    assert str(path) in str(error.value)


def test_bad_npz_shapes_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, frame=np.array([0, 1]), x_m=np.zeros((2, 2)))
    with pytest.raises(DetectionFileError, match="1-D and of one length"):
        load_detection_table(path, TIMESTAMPS_NS)
    np.savez(path, frame=np.array([0, 1]), x_m=np.zeros(3))
    with pytest.raises(DetectionFileError, match="1-D and of one length"):
        load_detection_table(path, TIMESTAMPS_NS)


def test_corrupt_npz_and_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip archive")
    with pytest.raises(DetectionFileError, match="not a readable .npz"):
        load_detection_table(corrupt, TIMESTAMPS_NS)
    other = tmp_path / "dets.json"
    other.write_text("{}")
    with pytest.raises(DetectionFileError, match="unsupported extension '.json'"):
        load_detection_table(other, TIMESTAMPS_NS)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_detection_table(tmp_path / "missing.csv", TIMESTAMPS_NS)


def test_detection_file_errors_are_value_errors() -> None:
    assert issubclass(DetectionFileError, ValueError)


def test_replay_detector_rejects_bad_score_threshold(tmp_path: Path) -> None:
    table = load_detection_table(_csv(tmp_path, HEADER), TIMESTAMPS_NS)
    with pytest.raises(ValueError, match="min_score"):
        ReplayDetector(table, 1.5, 50.0)
