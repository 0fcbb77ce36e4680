"""Fusion cycles recorded from real runs of the default scenario, in lockstep and in realtime
(tests/fixtures/fusion/, built by `python -m tests.fixtures.fusion.build`), replayed: a fresh "gp"
fuser reproduces a vehicle's recorded outputs from its first cycle on (held and refit cycles), and
on the largest recorded cycles "gp-exact" is the optimum scikit-learn finds with the posterior it
computes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.unit.vehicle_agent.collaboration.fusion import gp_reference as ref
from vehicle_agent.collaboration.fusion import make_fuser
from vehicle_agent.collaboration.recording import CycleRecord, cycle_from_arrays

FIXTURES = Path(__file__).resolve().parents[4] / "fixtures" / "fusion"
MODES = ("lockstep", "realtime")
ENTRIES_PER_FIXTURE = 12  # scikit-learn fits per fixture (the slowest part)


def _cycles(mode: str, group: str) -> list[CycleRecord]:
    with np.load(FIXTURES / f"{mode}.npz") as data:
        arrays = dict(data)
    records = []
    i = 0
    while f"{group}{i:02d}_fuser" in arrays:
        prefix = f"{group}{i:02d}_"
        records.append(cycle_from_arrays({k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}))
        i += 1
    return records


@pytest.mark.parametrize("mode", MODES)
def test_fixture_is_a_recorded_gp_run(mode: str) -> None:
    with np.load(FIXTURES / f"{mode}.npz") as data:
        meta = json.loads(str(data["meta"]))
    assert mode in meta["source"]
    seq = _cycles(mode, "seq")
    assert [c.cycle for c in seq] == list(range(1, len(seq) + 1)) and all(c.fuser == "gp" for c in seq)
    big = _cycles(mode, "big")
    assert sum(c.shared.pooled.n_nodes + c.local.pooled.n_nodes for c in big) > 20


@pytest.mark.parametrize("mode", MODES)
def test_gp_replays_the_recorded_sequence(mode: str) -> None:
    fuser = make_fuser("gp")
    for cycle in _cycles(mode, "seq"):
        out = fuser.fuse_cycle(cycle.query_s, cycle.local, cycle.shared)
        for got, want in zip(out, cycle.fused):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def _entries(cycles: list[CycleRecord]):
    """(category, cycle, node) of the recorded nodes with the most samples first."""
    entries = []
    for c_index, cycle in enumerate(cycles):
        for category, nodes in (("L", cycle.local), ("S", cycle.shared)):
            for node, n in enumerate(nodes.pooled.n_real.tolist()):
                entries.append((-n, c_index, category, node))
    return [(category, c_index, node) for _, c_index, category, node in sorted(entries)]


@pytest.mark.parametrize("mode", MODES)
def test_recorded_pools_fuse_to_the_independent_optimum(mode: str) -> None:
    check_cycles(_cycles(mode, "big"), mode)


def check_cycles(cycles: list[CycleRecord], label: str) -> None:
    """The entries of `cycles` with the most samples: "gp-exact" fuses them to scikit-learn's
    posterior at its hyperparameters, and no restart of scikit-learn finds a higher LML."""
    for category, c_index, node in _entries(cycles)[:ENTRIES_PER_FIXTURE]:
        cycle = cycles[c_index]
        fuser = make_fuser("gp-exact")
        out = fuser.fuse_cycle(cycle.query_s, cycle.local, cycle.shared)
        nodes = cycle.local if category == "L" else cycle.shared
        pool = nodes.pooled
        real = pool.mask[node]
        times, mean, var = pool.times_s[node, real], pool.mean_xy_m[node, real], pool.var_xy_m2[node, real]
        last = fuser.last["local" if category == "L" else "shared"]
        if category == "S":
            t, y, v, mu, std = ref.shared_working_values(times, mean, var)
        else:
            ego_var = cycle.local.ego_var_xy_m2[node]
            t, y, v, _ = ref.local_working_values(
                cycle.query_s, cycle.local.ego_state_xy_m[node], cycle.local.ego_mean_xy_m[node], ego_var, times, mean, var
            )
        for c in range(2):
            mt, my, mv = ref.merge_coincident(t, y[c], v[c])
            log_l, log_sf2, kernel = last.theta[node, c]
            at_ours = ref.sklearn_fit(mt, my, mv, trend=kernel == 1.0, fixed=(log_l, log_sf2))
            sk_mean = at_ours.predict(cycle.query_s[:, None])
            fused = (out.shared_mean_xy_m if category == "S" else out.local_mean_xy_m)[node, :, c]
            if category == "S":
                expected = sk_mean * std[c] + mu[c]
            else:
                expected = cycle.local.ego_mean_xy_m[node, :, c] + sk_mean * np.sqrt(np.maximum(ego_var[:, c], ref.EGO_VAR_FLOOR_M2))
            np.testing.assert_allclose(fused, expected, atol=1e-6)
            # the merge's constant is the same for every hyperparameter: compare LMLs on the merged samples
            ours_merged = at_ours.log_marginal_likelihood_value_
            kernels, sf2_bounds = (ref.LOCAL_KERNELS, ref.LOCAL_SF2_BOUNDS) if category == "L" else ((False,), ref.SF2_BOUNDS)
            best = max(
                ref.sklearn_fit(mt, my, mv, trend=tr, restarts=6, sf2_bounds=sf2_bounds).log_marginal_likelihood_value_ for tr in kernels
            )
            assert ours_merged >= best - 1e-3, (label, category, node, c, last.theta[node, c])
