"""Channel figures are written, also for empty inputs."""

from __future__ import annotations

import numpy as np
import pytest

from netem.params import ChannelParams
from netem.plots import plot_delay_by_size_class, plot_delay_vs_size, plot_packet_sizes

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path):
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 1000


@pytest.fixture(scope="module")
def packets():
    rng = np.random.default_rng(0)
    sizes = rng.integers(100, 1600, 500)
    delays = 0.0197 * sizes + rng.lognormal(3.135, 0.182, 500)
    delays[::10] = np.nan  # lost
    return sizes, delays


def test_packet_sizes(tmp_path):
    rng = np.random.default_rng(0)
    sizes = {"iv_0": rng.integers(200, 1800, 100), "iv_1": rng.integers(100, 900, 50), "iv_2": np.array([])}
    plot_packet_sizes(sizes, tmp_path / "s.png", dict.fromkeys(sizes, 1500))
    assert_png(tmp_path / "s.png")
    plot_packet_sizes(sizes, tmp_path / "mixed.png", {"iv_0": 1500, "iv_1": 1200, "iv_2": 900})  # per-vehicle link budgets
    assert_png(tmp_path / "mixed.png")


def test_packet_sizes_needs_every_vehicles_budget(tmp_path):
    with pytest.raises(ValueError, match=r"no packet budget given for \['iv_1'\]"):
        plot_packet_sizes({"iv_0": np.array([900]), "iv_1": np.array([800])}, tmp_path / "s.png", {"iv_0": 1500})


@pytest.mark.parametrize("data", [{}, {"iv_0": np.array([])}, {"iv_0": [np.nan]}])
def test_packet_sizes_no_data(tmp_path, data):
    plot_packet_sizes(data, tmp_path / "s.png", dict.fromkeys(data, 1500))
    assert_png(tmp_path / "s.png")


def test_delay_plots(tmp_path, packets):
    plot_delay_vs_size(*packets, tmp_path / "a.png")
    plot_delay_vs_size(*packets, tmp_path / "b.png", params=ChannelParams(delay_enabled=False))
    plot_delay_by_size_class(*packets, tmp_path / "c.png")
    for name in ("a.png", "b.png", "c.png"):
        assert_png(tmp_path / name)


@pytest.mark.parametrize("sizes, delays", [([], []), ([100], [np.nan]), ([500, 500], [30.0, 30.0])])
def test_delay_plots_degenerate_inputs(tmp_path, sizes, delays):
    plot_delay_vs_size(np.array(sizes), np.array(delays), tmp_path / "sub" / "a.png")
    plot_delay_by_size_class(np.array(sizes), np.array(delays), tmp_path / "sub" / "b.png")
    assert_png(tmp_path / "sub" / "a.png")
    assert_png(tmp_path / "sub" / "b.png")
