"""Fuser inputs (fusion/pooled.py): PooledSamples and its checks."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_agent.collaboration.fusion import LocalNodes, PooledSamples, SharedNodes


@pytest.mark.parametrize(
    "field, kwargs",
    [
        ("times_s", {"times_s": np.zeros(3)}),
        ("mean_xy_m", {"mean_xy_m": np.zeros((1, 3, 3))}),
        ("var_xy_m2", {"var_xy_m2": np.zeros((1, 3, 2))}),
        ("mask", {"mask": np.ones((1, 3))}),
        ("mean_xy_m", {"mean_xy_m": np.full((1, 3, 2), np.nan)}),
    ],
    ids=["times-shape", "mean-shape", "var-nonpositive", "mask-dtype", "mean-nan"],
)
def test_pooled_samples_validation(field: str, kwargs: dict[str, np.ndarray]) -> None:
    base = {
        "times_s": np.zeros((1, 3)),
        "mean_xy_m": np.zeros((1, 3, 2)),
        "var_xy_m2": np.ones((1, 3, 2)),
        "mask": np.ones((1, 3), dtype=bool),
    }
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        PooledSamples(**base)


def test_pooled_samples_padding_may_hold_zero_variance() -> None:
    pool = PooledSamples(np.zeros((1, 2)), np.zeros((1, 2, 2)), np.array([[[1.0, 1.0], [0.0, 0.0]]]), np.array([[True, False]]))
    assert pool.n_real.tolist() == [1]


def test_from_lists_pads_and_validates() -> None:
    pool = PooledSamples.from_lists(
        [np.array([0.1]), np.array([0.1, 0.2])], [np.zeros((1, 2)), np.ones((2, 2))], [np.ones((1, 2)), np.ones((2, 2))]
    )
    assert pool.times_s.shape == (2, 2)
    assert pool.mask.tolist() == [[True, False], [True, True]]
    with pytest.raises(ValueError, match=r"means\[0\]"):
        PooledSamples.from_lists([np.array([0.1])], [np.zeros((2, 2))], [np.ones((1, 2))])
    with pytest.raises(ValueError, match="one entry per node"):
        PooledSamples.from_lists([np.array([0.1])], [], [])


def test_node_sets_name_what_is_wrong() -> None:
    pool = PooledSamples.from_lists([np.array([0.1])], [np.zeros((1, 2))], [np.ones((1, 2))])
    with pytest.raises(TypeError, match="local.pooled must be a PooledSamples"):
        LocalNodes([0], None, np.zeros((1, 3, 2)), np.ones((1, 3, 2)), "pool").check(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shared.keys has 2 entries"):
        SharedNodes([0, 1], pool).check()
    assert LocalNodes([0], None, np.zeros((1, 3, 2)), np.ones((1, 3, 2)), pool).check(3).ego_state_xy_m is None
