"""`packet_table` lays a Packet out byte for byte as the generated FlatBuffers builder code does."""

from __future__ import annotations

import itertools

import flatbuffers
import numpy as np
import pytest

from schemas.v2v import Packet as fb_packet
from schemas.v2v.Packet import Packet
from vehicle_agent.codec.packet import SCHEMA_VERSION, create_header, packet_table

# every field of the Header struct, at extreme values
HEADER = (
    -(2**62) + 3,
    2**61 + 5,
    -123456789,
    2**64 - 7,
    -(2**31),
    2**31 - 1,
    2**32 - 1,
    0.1,
    0.08,
    832117511,
    -32768,
    65535,
    255,
    1,
    65534,
)


def built(header: tuple[object, ...], sender: bytes, frame: bytes | None, schema_version: int) -> bytes:
    """The same table through the generated code (the order `packet._serialize` used to call it in)."""
    builder = flatbuffers.Builder(0)
    frame_vector = None if frame is None else builder.CreateNumpyVector(np.frombuffer(frame, dtype=np.uint8))
    sender_offset = builder.CreateString(sender)
    fb_packet.Start(builder)
    fb_packet.AddHeader(builder, create_header(builder, *header))
    fb_packet.AddSenderId(builder, sender_offset)
    if frame_vector is not None:
        fb_packet.AddTargetsZstd(builder, frame_vector)
    fb_packet.AddSchemaVersion(builder, schema_version)
    builder.Finish(fb_packet.End(builder))
    return bytes(builder.Output())


@pytest.mark.parametrize("schema_version", [0, 1, SCHEMA_VERSION, 0xFFFF])
def test_same_bytes_as_the_builder_for_every_padding(schema_version: int) -> None:
    # every residue of the frame and sender lengths modulo the 8-byte alignment, and none
    for n_frame, n_sender in itertools.product([None, *range(26)], range(19)):
        frame = None if n_frame is None else bytes((7 * i + 1) % 256 for i in range(n_frame))
        sender = bytes(range(97, 97 + n_sender))
        assert packet_table(HEADER, sender, frame, schema_version) == built(HEADER, sender, frame, schema_version), (n_frame, n_sender)


def test_generated_reader_reads_the_fields_back() -> None:
    frame = bytes(range(200)) * 3
    root = Packet.GetRootAs(packet_table(HEADER, b"iv_12", frame, SCHEMA_VERSION), 0)
    assert root.SchemaVersion() == SCHEMA_VERSION
    assert root.SenderId() == b"iv_12"
    assert root.TargetsZstdAsNumpy().tobytes() == frame
    assert root.Header().Sequence() == HEADER[6]


def test_fields_that_do_not_fit_are_refused() -> None:
    with pytest.raises(ValueError, match="header field"):
        packet_table((2**63, *HEADER[1:]), b"iv_0", None, SCHEMA_VERSION)
    with pytest.raises(ValueError, match="schema_version"):
        packet_table(HEADER, b"iv_0", None, 1 << 16)
