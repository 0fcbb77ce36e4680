"""Late fusion of local and shared forecasts (paper, "Fusion Mechanism").

One concept per module:

- `pooled`: what a fuser is given (`PooledSamples`, `LocalNodes`, `SharedNodes`) and its checks;
- `protocol`: the `Fuser` protocol (`fuse_cycle` + `forget`) and `FuserBase` (`fuse_local`,
  `fuse_shared`);
- `gp_model`: the GP model (kernels, bounds, the working values of each category);
- `gp_linalg`, `gp_search`: the compiled numerics, exact on arbitrary sample times, and the global
  LML search;
- `gp_fuser`: the "gp-exact" and "gp" fusers;
- `baselines`: "ivw" and "none".
"""

from __future__ import annotations

from vehicle_agent.collaboration.fusion.baselines import IVWFuser, NoFusionFuser
from vehicle_agent.collaboration.fusion.gp_fuser import GP_REFIT_PERIOD_CYCLES, GPFuser
from vehicle_agent.collaboration.fusion.gp_model import LENGTH_BOUNDS_S, NOISE_FLOOR, SF2_BOUNDS, STD_FLOOR_M
from vehicle_agent.collaboration.fusion.pooled import LocalNodes, PooledSamples, SharedNodes
from vehicle_agent.collaboration.fusion.protocol import FusedCycle, Fuser, FuserBase
from vehicle_agent.config import FUSION_METHODS

FUSER_KINDS = FUSION_METHODS  # the configuration's choices (config.FusionConfig.method)


def make_fuser(kind: str) -> FuserBase:
    """A fresh fuser of the given kind, one of FUSER_KINDS."""
    if kind == "gp":
        return GPFuser(exact=False, refit_period_cycles=GP_REFIT_PERIOD_CYCLES)
    if kind == "gp-exact":
        return GPFuser(exact=True)
    if kind == "ivw":
        return IVWFuser()
    if kind == "none":
        return NoFusionFuser()
    raise ValueError(f"kind must be one of {FUSER_KINDS}, got {kind!r}")


__all__ = [
    "FUSER_KINDS",
    "GP_REFIT_PERIOD_CYCLES",
    "LENGTH_BOUNDS_S",
    "NOISE_FLOOR",
    "SF2_BOUNDS",
    "STD_FLOOR_M",
    "FusedCycle",
    "Fuser",
    "FuserBase",
    "GPFuser",
    "IVWFuser",
    "LocalNodes",
    "NoFusionFuser",
    "PooledSamples",
    "SharedNodes",
    "make_fuser",
]
