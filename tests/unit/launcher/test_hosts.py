"""The hosts file and the coordinator <-> host messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from launcher.host_messages import (
    COMMANDS,
    REPORT_TYPES,
    Assign,
    Exited,
    HostMessageError,
    Spawn,
    decode_host_message,
    encode_host_message,
)
from launcher.hosts import HostsSpec, check_listen_endpoint
from vehicle_agent.transport.records import encode_record


def test_messages_round_trip_with_their_bytes() -> None:
    assign = Assign("r1", ["iv_1", "iv_2"], bytes(range(256)) * 3)
    assert decode_host_message(encode_host_message(assign), COMMANDS) == assign
    spawn = Spawn("r1", "iv_1", 2, {"vehicle_id": "iv_1", "peers": ["iv_0"]})
    assert decode_host_message(encode_host_message(spawn), COMMANDS) == spawn
    exited = Exited("r1", "iv_1", 1, 4242, -9, b"")
    assert decode_host_message(encode_host_message(exited), REPORT_TYPES) == exited


@pytest.mark.parametrize(
    ("payload", "error"),
    [
        (b"\x01\x02", "not a host message"),
        (encode_host_message(Exited("r1", "iv_1", 1, 7, 0, b"log")), "where assign or spawn"),
        (encode_record({"kind": "spawn", "run_id": "r1", "vehicle": "iv_1", "start": "2", "config": {}}), "'start' is '2'"),
        (encode_record({"kind": "spawn", "run_id": "r1", "vehicle": "iv_1", "config": {}}), "lacks field 'start'"),
        (encode_record({"kind": "release", "run_id": "r1", "extra": 1}), "unknown field(s) ['extra']"),
    ],
    ids=["garbage", "a report where a command is due", "wrong type", "missing field", "unknown field"],
)
def test_bad_messages_are_named(payload: bytes, error: str) -> None:
    with pytest.raises(HostMessageError) as raised:
        decode_host_message(payload, COMMANDS)
    assert error in str(raised.value)


def test_hosts_file_assigns_vehicles(tmp_path: Path) -> None:
    path = tmp_path / "hosts.toml"
    path.write_text('[hosts.h1]\nvehicles = ["iv_1", "iv_2"]\n[hosts.h2]\nvehicles = ["iv_3"]\n')
    spec = HostsSpec.load(path)
    assert spec.hosts == {"h1": ("iv_1", "iv_2"), "h2": ("iv_3",)}
    assert spec.host_of("iv_2") == "h1" and spec.host_of("iv_0") is None
    spec.check(["iv_0", "iv_1", "iv_2", "iv_3"])
    with pytest.raises(ValueError, match=r"\['iv_3'\] that the run does not have"):
        spec.check(["iv_0", "iv_1", "iv_2"])


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ('[hosts.h1]\nvehicles = ["iv_1"]\n[hosts.h2]\nvehicles = ["iv_1"]\n', "assigned to both 'h1' and 'h2'"),
        ('[hosts.h1]\nvehicle = ["iv_1"]\n', "expected exactly one key"),
        ("[hosts.h1]\nvehicles = [1]\n", "must be a list of vehicle ids"),
        ('[host.h1]\nvehicles = ["iv_1"]\n', "expected only [hosts.<name>] tables"),
        ('[hosts."a/b"]\nvehicles = ["iv_1"]\n', "without '/'"),
        ("[hosts.h1\n", "hosts file"),
    ],
    ids=["vehicle twice", "misspelt key", "not ids", "misspelt table", "bad host name", "bad toml"],
)
def test_bad_hosts_files_are_refused(tmp_path: Path, text: str, error: str) -> None:
    path = tmp_path / "hosts.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as raised:
        HostsSpec.load(path)
    assert error in str(raised.value)


@pytest.mark.parametrize("endpoint", ["10.0.0.1:7447", "tcp/10.0.0.1", "tcp/10.0.0.1:0", "tcp/0.0.0.0:7447", "foo/1.2.3.4:5"])
def test_listen_endpoints_need_an_address_and_port(endpoint: str) -> None:
    with pytest.raises(ValueError, match="--listen"):
        check_listen_endpoint(endpoint)
    assert check_listen_endpoint("tcp/10.213.0.1:7447") == "tcp/10.213.0.1:7447"
