"""The V2V channel model: when (and whether) a broadcast reaches each receiver.

netem.channel: the models and `make_channel`; netem.profile: TOML profile files;
netem.validation: model quantiles and checks of recorded deliveries; netem.plots: figures
(import it explicitly: it pulls in matplotlib).
"""

from netem.channel import (
    PROFILES,
    ChannelModel,
    ChannelParams,
    Delivery,
    IdealChannel,
    LinkOverride,
    NetemChannel,
    make_channel,
    stable_hash,
)

__all__ = [
    "PROFILES",
    "ChannelModel",
    "ChannelParams",
    "Delivery",
    "IdealChannel",
    "LinkOverride",
    "NetemChannel",
    "make_channel",
    "stable_hash",
]
