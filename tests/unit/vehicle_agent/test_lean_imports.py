"""The agent's import graph stays lean (issue 17): a Kalman-filter agent's runtime, imported in a
fresh interpreter, loads none of the heavy modules it does not use, and the assignment solver it
loads instead of scipy.optimize is scipy's own."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from vehicle_agent.runtime import peak_rss_mb
from vehicle_agent.scipy_parts import linear_sum_assignment

# what an agent with the Kalman predictor must never import: torch only for learned predictors,
# scipy.optimize (which pulls in sparse, special, fft and spatial) replaced by its solver alone.
# (yaml is left out: numba imports it itself, for its config file, about 1 MB.)
HEAVY = ["torch", "sklearn", "matplotlib", "pyarrow", "zarr"] + [f"scipy.{m}" for m in ("optimize", "sparse", "special", "fft", "spatial")]

_PROBE = """
import json, sys
import vehicle_agent.cli, vehicle_agent.runtime
from vehicle_agent.collaboration.layer import CollaborationLayer
from vehicle_agent.stack import VehicleStack
print(json.dumps(sorted(sys.modules)))
"""


def test_kalman_agent_runtime_imports_no_heavy_module() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], check=True, capture_output=True, text=True).stdout
    loaded = set(json.loads(out))
    assert "vehicle_agent.runtime" in loaded and "numba" in loaded  # the probe did import the agent
    heavy = sorted(m for m in HEAVY if m in loaded)
    assert heavy == [], f"the agent runtime imports {heavy}; import them only where the configured stack uses them"


def test_assignment_is_scipys_solver() -> None:
    from scipy.optimize import linear_sum_assignment as public

    rng = np.random.default_rng(3)
    for shape in [(5, 5), (4, 7), (7, 4), (1, 1), (0, 3)]:
        cost = np.round(rng.uniform(0.0, 4.0, size=shape))  # rounded: many ties, where solvers may differ
        rows, cols = linear_sum_assignment(cost)
        expected_rows, expected_cols = public(cost)
        np.testing.assert_array_equal(rows, expected_rows)
        np.testing.assert_array_equal(cols, expected_cols)
    with pytest.raises(ValueError):
        linear_sum_assignment(np.array([[np.nan, 1.0], [1.0, 0.0]]))


def test_peak_rss_is_this_process_own() -> None:
    # a forked-and-exec'd child reports its own high-water mark, not its parent's (ru_maxrss does)
    probe = "from vehicle_agent.runtime import peak_rss_mb; print(peak_rss_mb())"
    ballast = np.ones(400 * 1024 * 1024 // 8)  # touched: the parent's RSS 400 MB above a bare child's
    child_mb = float(subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True).stdout)
    parent_mb = peak_rss_mb()
    del ballast
    assert parent_mb > 400.0
    assert child_mb < parent_mb - 300.0


def test_assignment_falls_back_to_the_public_import(monkeypatch: pytest.MonkeyPatch) -> None:
    # a scipy whose layout has no optimize/_lsap extension: the ordinary import, the same solver
    from scipy.optimize import linear_sum_assignment as public

    from vehicle_agent import scipy_parts as assignment

    monkeypatch.setattr(assignment.importlib.machinery, "EXTENSION_SUFFIXES", [".no-such-suffix"])
    assert assignment._load_solver() is public
