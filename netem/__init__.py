"""The V2V channel model: when (and whether) a broadcast reaches each receiver."""

from netem.channel import ChannelModel, Delivery, IdealChannel, make_channel

__all__ = ["ChannelModel", "Delivery", "IdealChannel", "make_channel"]
