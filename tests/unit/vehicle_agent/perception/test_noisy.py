"""The noisy detector: seeded determinism, noise growing with distance, misses growing with
occlusion and distance, the occlusion cut, clutter, and no ground-truth ids."""

from __future__ import annotations

import numpy as np
import pytest

from netem.hashing import stable_hash
from vehicle_agent.config import NoisyDetectorConfig, PerceptionConfig
from vehicle_agent.perception.detections import UNKNOWN_ID, Detections, FrameView
from vehicle_agent.perception.noisy import NoisyDetector, frame_generator, miss_probability, position_noise_std_m

RANGE_M = 50.0
NO_MISSES = {"p_miss_base": 0.0, "p_miss_occlusion": 0.0, "p_miss_range": 0.0}


def _view(xy: np.ndarray, occlusion: np.ndarray | None = None, object_class: int = 0) -> FrameView:
    n = xy.shape[0]
    return FrameView(
        ego_xy_m=np.zeros(2),
        ego_yaw_rad=0.0,
        in_range=Detections(
            object_id=np.arange(100, 100 + n, dtype=np.int64),
            object_class=np.full(n, object_class, dtype=np.int64),
            xy_m=xy.astype(np.float64),
            size_m=np.tile([4.5, 1.9, 1.5], (n, 1)),
            yaw_rad=np.zeros(n),
            occlusion=np.zeros(n) if occlusion is None else occlusion.astype(np.float64),
        ),
    )


def _ring(distance_m: float, n: int) -> np.ndarray:
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return distance_m * np.column_stack([np.cos(angle), np.sin(angle)])


def _detector(config: NoisyDetectorConfig | None = None, *, seed: int = 0, vehicle: str = "iv_0", threshold: float = 0.75) -> NoisyDetector:
    return NoisyDetector(config or NoisyDetectorConfig(), threshold, RANGE_M, seed, vehicle)


def _same(a: Detections, b: Detections) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=f != "object_id")
        for f in ("object_id", "object_class", "xy_m", "size_m", "yaw_rad", "occlusion")
    )


def test_identical_seeds_give_identical_detections() -> None:
    view = _view(_ring(20.0, 30), occlusion=np.linspace(0, 0.7, 30))
    config = NoisyDetectorConfig(false_positives_per_frame=2.0)
    for frame in range(5):
        assert _same(_detector(config).detect(view, frame), _detector(config).detect(view, frame))


@pytest.mark.parametrize(
    ("seed", "vehicle", "frame"), [(1, "iv_0", 3), (0, "iv_1", 3), (0, "iv_0", 4)], ids=["other-seed", "other-vehicle", "other-frame"]
)
def test_each_seed_vehicle_and_frame_has_its_own_stream(seed: int, vehicle: str, frame: int) -> None:
    view = _view(_ring(20.0, 30))
    reference = _detector(seed=0, vehicle="iv_0").detect(view, 3)
    other = _detector(seed=seed, vehicle=vehicle).detect(view, frame)
    assert not _same(reference, other)


def test_stable_hash_does_not_depend_on_the_process() -> None:
    # blake2b, not the per-process salted built-in hash: this value holds in every run.
    assert stable_hash("iv_0") == 18358912468955541117
    assert stable_hash("iv_0") != stable_hash("iv_1")
    a = frame_generator(7, "iv_2", 11).random(4)
    np.testing.assert_array_equal(a, frame_generator(7, "iv_2", 11).random(4))


@pytest.mark.parametrize(("distance_m", "expected_m"), [(0.0, 0.05), (10.0, 0.08), (50.0, 0.2)], ids=["at-sensor", "10m", "50m"])
def test_position_noise_formula(distance_m: float, expected_m: float) -> None:
    assert position_noise_std_m(np.array([distance_m]), NoisyDetectorConfig())[0] == pytest.approx(expected_m)


def test_noise_scale_grows_with_distance() -> None:
    config = NoisyDetectorConfig(**NO_MISSES)
    near, far = _ring(5.0, 200), _ring(45.0, 200)
    errors: dict[str, list[np.ndarray]] = {"near": [], "far": []}
    detector = _detector(config)
    for frame in range(20):
        for name, xy in (("near", near), ("far", far)):
            detections = detector.detect(_view(xy), frame)
            assert len(detections) == xy.shape[0]
            errors[name].append(detections.xy_m - xy)
    std_near = float(np.std(np.concatenate(errors["near"])))
    std_far = float(np.std(np.concatenate(errors["far"])))
    assert std_near == pytest.approx(0.05 + 0.003 * 5.0, rel=0.05)
    assert std_far == pytest.approx(0.05 + 0.003 * 45.0, rel=0.05)


@pytest.mark.parametrize(
    ("distance_m", "occlusion", "expected"),
    [(0.0, 0.0, 0.02), (25.0, 0.0, 0.07), (0.0, 0.5, 0.27), (50.0, 0.7, 0.47), (50.0, 1.0, 0.62)],
    ids=["clear-near", "clear-mid", "half-hidden", "far-hidden", "all-terms"],
)
def test_miss_probability_formula(distance_m: float, occlusion: float, expected: float) -> None:
    assert miss_probability(np.array([distance_m]), np.array([occlusion]), RANGE_M, NoisyDetectorConfig())[0] == pytest.approx(expected)


def test_miss_probability_is_clipped() -> None:
    config = NoisyDetectorConfig(p_miss_base=0.9, p_miss_occlusion=1.0)
    assert miss_probability(np.array([10.0]), np.array([0.5]), RANGE_M, config)[0] == 1.0


def test_misses_grow_with_occlusion() -> None:
    n = 400
    config = NoisyDetectorConfig(p_miss_base=0.0, p_miss_occlusion=0.5, p_miss_range=0.0)
    rates = []
    for occlusion in (0.0, 0.3, 0.6):
        view = _view(_ring(20.0, n), occlusion=np.full(n, occlusion))
        seen = sum(len(_detector(config).detect(view, frame)) for frame in range(10))
        rates.append(1.0 - seen / (10 * n))
    assert rates[0] == 0.0
    assert rates[1] == pytest.approx(0.15, abs=0.03) and rates[2] == pytest.approx(0.30, abs=0.03)


def test_misses_grow_with_distance() -> None:
    n = 400
    config = NoisyDetectorConfig(p_miss_base=0.0, p_miss_occlusion=0.0, p_miss_range=0.4)
    near = sum(len(_detector(config).detect(_view(_ring(5.0, n)), f)) for f in range(10)) / (10 * n)
    far = sum(len(_detector(config).detect(_view(_ring(45.0, n)), f)) for f in range(10)) / (10 * n)
    assert 1 - near == pytest.approx(0.04, abs=0.02) and 1 - far == pytest.approx(0.36, abs=0.03)


@pytest.mark.parametrize("threshold", [0.5, 0.75], ids=["cut-0.5", "cut-0.75"])
def test_boxes_above_the_occlusion_threshold_are_never_detected(threshold: float) -> None:
    occlusion = np.array([0.0, 0.4, 0.6, 0.8, 1.0])
    view = _view(_ring(10.0, 5), occlusion=occlusion)
    detector = _detector(NoisyDetectorConfig(**NO_MISSES), threshold=threshold)
    for frame in range(5):
        detections = detector.detect(view, frame)
        np.testing.assert_array_equal(detections.occlusion, occlusion[occlusion <= threshold])


def test_detections_carry_no_ground_truth_id_but_keep_class_and_size() -> None:
    detections = _detector(NoisyDetectorConfig(**NO_MISSES)).detect(_view(_ring(10.0, 6), object_class=5), 0)
    assert detections.object_id.tolist() == [UNKNOWN_ID] * 6
    assert detections.object_class.tolist() == [5] * 6
    np.testing.assert_array_equal(detections.size_m, np.tile([4.5, 1.9, 1.5], (6, 1)))


def test_clutter_count_is_poisson_and_inside_the_range() -> None:
    config = NoisyDetectorConfig(**NO_MISSES, false_positives_per_frame=3.0)
    detector = _detector(config)
    counts = []
    for frame in range(300):
        detections = detector.detect(_view(np.zeros((0, 2))), frame)
        counts.append(len(detections))
        assert np.all(np.linalg.norm(detections.xy_m, axis=1) <= RANGE_M)
        assert np.all(np.isnan(detections.occlusion)) and np.all(detections.object_id == UNKNOWN_ID)
    assert np.mean(counts) == pytest.approx(3.0, abs=0.3)


@pytest.mark.parametrize(
    "field", ["sigma_base_m", "sigma_per_m", "yaw_std_rad", "p_miss_base", "p_miss_occlusion", "p_miss_range", "false_positives_per_frame"]
)
def test_negative_parameters_are_rejected_with_their_name(field: str) -> None:
    with pytest.raises(ValueError, match=f"perception.noisy.{field}"):
        NoisyDetectorConfig(**{field: -0.1})


def test_bad_threshold_and_range_are_refused_where_perception_is_configured() -> None:
    with pytest.raises(ValueError, match=r"perception.occlusion_threshold must be in \[0, 1\], got 1.5"):
        PerceptionConfig(detector="noisy", occlusion_threshold=1.5)
    with pytest.raises(ValueError, match="perception.range_m must be positive, got 0.0"):
        PerceptionConfig(detector="noisy", range_m=0.0)
