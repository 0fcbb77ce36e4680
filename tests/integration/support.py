"""Helpers for tests that start real launcher, agent and collector processes on loopback."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from launcher.scenarios import resolve_scenario
from schemas.v2v.Packet import Packet
from vehicle_agent.codec.certificates import Authority, digest_to_hex
from vehicle_agent.codec.packet import HEADER_STRUCT, decode_packet, encode_packet
from vehicle_agent.codec.signing import SIGNATURE_BYTES, PacketSigner
from vehicle_agent.transport.keys import RunKeys
from vehicle_agent.transport.session import client_config


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes; never a fixed sleep."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers kill(0); it is gone for our purposes once reaped or defunct.
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except OSError:
        return False


def logged_pids(run_dir: Path) -> dict[str, int]:
    """pid of every process of a run, from the structured logs (`alive` / `run_start` events)."""
    pids: dict[str, int] = {}
    for log in (run_dir / "logs").glob("*.log"):
        for line in log.read_text().splitlines():
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if event.get("event") in ("alive", "run_start") and "pid" in event:
                pids[log.stem] = int(event["pid"])
    return pids


def launch(args: list[str], timeout_s: float = 240.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """`python -m launcher ARGS` with extra environment variables `env`."""
    full_env = {**os.environ, **env} if env else None
    return subprocess.run(
        [sys.executable, "-m", "launcher", *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
        env=full_env,
    )


def launch_concurrently(
    arg_lists: Sequence[list[str]], timeout_s: float = 360.0, workers: int = 2, envs: Sequence[dict[str, str] | None] | None = None
) -> list[subprocess.CompletedProcess[str]]:
    """`launch` each of `arg_lists` (with the matching extra environment of `envs`), `workers` at
    a time, results in the same order. Lockstep metrics do not depend on the OS scheduling, so
    runs that share the machine stay comparable; a run's serial phases (imports, scoring) overlap
    with another's."""
    jobs = list(zip(arg_lists, envs if envs is not None else [None] * len(arg_lists), strict=True))
    return run_concurrently([functools.partial(launch, args, timeout_s, env) for args, env in jobs], workers)


Launch = Callable[[], subprocess.CompletedProcess[str]]


def run_concurrently(jobs: Sequence[Launch], workers: int = 2) -> list[subprocess.CompletedProcess[str]]:
    """Each job (a launch), `workers` at a time; results in the same order."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda job: job(), jobs))


def launch_killing_collector(args: list[str], out: Path, after_bytes: int = 2_000_000) -> subprocess.CompletedProcess[str]:
    """`launch` ARGS (which run into `out`), with the collector SIGKILLed once it holds
    `after_bytes` of iv_0's records; the launcher is to restart it."""
    command = [sys.executable, "-m", "launcher", *args]
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        records = out / "collected" / "iv_0.rec"
        if wait_for(lambda: records.is_file() and records.stat().st_size >= after_bytes, timeout_s=180.0):
            os.kill(logged_pids(out)["collector"], signal.SIGKILL)
        stdout, stderr = run.communicate(timeout=360.0)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    return subprocess.CompletedProcess(command, run.returncode, stdout, stderr)


def builtin_excerpt(path: Path, seconds: float, seed: int = 0, n_ivs: int = 4) -> Path:
    """The first `seconds` of the default scenario (builtin:urban with `seed` and `n_ivs` IVs) as a
    scenario file: for the runs that test processes, which need the scene's traffic but not all
    25 s of it (nor always four vehicles)."""
    full = resolve_scenario(f"builtin:urban?ivs={n_ivs}", seed)
    n = int(round(seconds / full.dt_s)) + 1
    frames = slice(0, n)
    excerpt = dataclasses.replace(
        full,
        name=f"builtin:urban[:{seconds:g}s]",
        timestamps_ns=full.timestamps_ns[frames],
        position_m=full.position_m[frames],
        yaw_rad=full.yaw_rad[frames],
        velocity_mps=full.velocity_mps[frames],
        valid=full.valid[frames],
    )
    excerpt.save(path)
    return path


def read_metrics(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "metrics.json").read_text())


def launcher_event(run_dir: Path, event: str) -> dict[str, Any] | None:
    """The first `event` entry of the run's launcher log (None until it is written)."""
    log = run_dir / "logs" / "launcher.log"
    if not log.is_file():
        return None
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if entry.get("event") == event:
            return dict(entry)
    return None


@dataclasses.dataclass(frozen=True)
class AttackedRun:
    """A realtime run of the default scenario into which an intruder put `attacks` on `sender`'s
    key, then `flood` packets (FLOOD_RATE_HZ) on that key too (without the router's sender cap,
    every other agent hears each of them), then `rogue` packets on the key of a vehicle that does not exist (which no agent
    subscribes to: the router drops them)."""

    result: subprocess.CompletedProcess[str]
    out: Path
    sender: str
    attacks: list[bytes]
    flood: int
    flood_seconds: float
    rogue: int


FLOOD_PACKETS = 100_000
FLOOD_RATE_HZ = 10_000.0
ROGUE_KEY = "rogue"
ROGUE_PACKETS = 1_000  # after the flood, on ROGUE_KEY
ROGUE_PRIVATE_KEY = bytes(range(1, 33))  # the intruder's own Ed25519 key


@dataclasses.dataclass(frozen=True)
class CertifiedIntruder:
    """What an intruder signs valid-looking packets with: its own key, under a digest no
    certificate has (`unknown_digest`, varied per packet) or under a certificate the run's
    authority once issued it and then revoked (`revoked_digest`)."""

    private_key: bytes
    revoked_digest: int


def revoked_intruder(run_seed: int, vehicle_id: str) -> CertifiedIntruder:
    """An intruder holding a certificate for `vehicle_id` from the test fleet's authority (seed
    `run_seed`), which the run revokes (`fleet_revoking`)."""
    signer = PacketSigner(ROGUE_PRIVATE_KEY)
    certificate = Authority.from_seed(run_seed).issue(vehicle_id, signer.public_key_bytes, 0, 2**63 - 1, serial=200)
    return CertifiedIntruder(ROGUE_PRIVATE_KEY, certificate.digest)


def fleet_revoking(path: Path, digest: int) -> Path:
    """A fleet file (the default fleet) whose [revocation] lists the certificate `digest`."""
    path.write_text(f'[revocation]\ncertificates = ["{digest_to_hex(digest)}"]\n')
    return path


def resigned(genuine: bytes, signer: PacketSigner, digest: int, sequence_ahead: int, stamp_ahead_ns: int = 0) -> bytes:
    """A genuine signed packet with its certificate digest replaced, its sequence `sequence_ahead`
    further and its stamp `stamp_ahead_ns` later, signed again with `signer`: valid-looking (fresh,
    with the stamp moved to when it is sent), under a certificate that is not its sender's."""
    body = bytearray(genuine[:-SIGNATURE_BYTES])
    position = Packet.GetRootAs(bytes(body), 0).Header()._tab.Pos
    fields = list(HEADER_STRUCT.unpack_from(body, position))
    fields[3], fields[6] = digest, fields[6] + sequence_ahead  # certificate_digest, sequence
    fields[0] += stamp_ahead_ns  # gps_send_time_ns
    HEADER_STRUCT.pack_into(body, position, *fields)
    return bytes(body) + signer.sign(bytes(body))


def flood_payloads(
    genuine: list[bytes], n: int, seed: int, intruder: CertifiedIntruder | None = None, stamp_ahead_ns: int = 0
) -> list[bytes]:
    """`n` hostile buffers from the genuine packets `genuine`: in equal shares random garbage (0 to
    1,500 bytes), exact replays, copies with 1-8 random bytes changed, copies cut short or
    lengthened, and copies with a run of bytes overwritten; with an `intruder` also copies signed
    with its key under a random (unknown) certificate digest, and under its revoked certificate
    (sequence numbers ahead of the genuine ones, so the replay check lets them by, and stamps
    `stamp_ahead_ns` after their source's). None can pass a receiver's checks."""
    rng = np.random.default_rng(seed)
    payloads: list[bytes] = []
    kinds = 5 if intruder is None else 7
    signer = PacketSigner(intruder.private_key) if intruder is not None else None
    for k in range(n):
        kind = k % kinds
        source = genuine[int(rng.integers(len(genuine)))]
        if intruder is not None and signer is not None and kind >= 5:
            digest = int(rng.integers(1, 2**63)) if kind == 5 else intruder.revoked_digest
            payloads.append(resigned(source, signer, digest, 1_000_000 + k, stamp_ahead_ns))
        elif kind == 0:
            payloads.append(rng.bytes(int(rng.integers(0, 1501))))
        elif kind == 1:
            payloads.append(source)
        elif kind == 2:
            mutated = bytearray(source)
            for position in rng.integers(0, len(mutated), int(rng.integers(1, 9))):
                mutated[int(position)] = int(rng.integers(256))
            payloads.append(bytes(mutated))
        elif kind == 3:
            cut = int(rng.integers(0, 2 * len(source)))
            payloads.append(source[:cut] if cut < len(source) else source + rng.bytes(cut - len(source)))
        else:
            mutated = bytearray(source)
            start = int(rng.integers(len(mutated)))
            run = rng.bytes(int(rng.integers(1, 65)))
            mutated[start : start + len(run)] = run
            payloads.append(bytes(mutated[: len(source)]))
    return payloads


def run_realtime_under_attack(out: Path, sender_rate_cap: bool = False) -> AttackedRun:
    """Start the default scenario in realtime; once a genuine packet is on the wire, an intruder
    session on the run's router sends, on that sender's key: an empty buffer, zeros, garbage, a
    copy with a flipped signature bit, a replay of the genuine packet and the packet re-encoded
    under an unknown sender id; then it floods FLOOD_PACKETS hostile buffers (flood_payloads,
    with the certified kinds: the run revokes the intruder's certificate) at FLOOD_RATE_HZ on
    that sender's key (its own agent does not subscribe to it), then ROGUE_PACKETS on a rogue key.
    `sender_rate_cap`: the router's cap on each session (launch-scenario run --sender-rate-cap);
    off, every flood packet reaches the receivers' own checks."""
    out.parent.mkdir(parents=True, exist_ok=True)
    intruder = revoked_intruder(0, "iv_0")  # the run's seed is 0; iv_0 is a peer of every other vehicle
    fleet = fleet_revoking(out.with_name(f"{out.name}_fleet.toml"), intruder.revoked_digest)
    command = [sys.executable, "-m", "launcher", "run", "--mode", "realtime", "--out", str(out), "--no-progress", "--fleet", str(fleet)]
    command.append("--sender-rate-cap" if sender_rate_cap else "--no-sender-rate-cap")
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        assert wait_for(lambda: launcher_event(out, "all_ready") is not None, timeout_s=90.0), "the run never got ready"
        start = launcher_event(out, "run_start")
        assert start is not None
        keys = RunKeys(start["run_id"])
        captured: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        session = zenoh.open(client_config(start["router"]))
        try:
            subscriber = session.declare_subscriber(
                keys.pred_all, lambda sample: captured.put((RunKeys.last_segment(sample.key_expr), sample.payload.to_bytes()))
            )
            sender, genuine = captured.get(timeout=30.0)
            forged = bytearray(genuine)
            forged[-10] ^= 0x40  # inside the signature
            unknown = encode_packet(dataclasses.replace(decode_packet(genuine), sender_id="iv_9"))
            attacks = [b"", b"\x00" * 40, bytes(range(200)), bytes(forged), genuine, unknown]
            for payload in attacks:  # at once: the replay is still fresh (a stale one is refused as stale)
                session.put(keys.pred(sender), payload)
            samples = [genuine]  # genuine packets (this session's own puts reach its subscriber too: not those)
            while len(samples) < 21:
                if (payload := captured.get(timeout=10.0)[1]) not in attacks:
                    samples.append(payload)
            subscriber.undeclare()
            # the certified forgeries are stamped an hour ahead, never stale on arrival: their
            # certificates refuse them (the other kinds keep their sources' stamps: copies of old
            # packets, most of them refused as stale once they are a second old)
            flood = flood_payloads(samples, FLOOD_PACKETS, seed=1, intruder=intruder, stamp_ahead_ns=3600 * 10**9)
            # on the genuine sender's own key: through the whole receive path of every other agent
            # (taking that sender's tokens where a forgery passes replay)
            on_key = session.declare_publisher(keys.pred(sender), congestion_control=zenoh.CongestionControl.BLOCK)
            flood_started = time.monotonic()
            for k, payload in enumerate(flood):
                lead_s = flood_started + k / FLOOD_RATE_HZ - time.monotonic()
                if lead_s > 0.001:
                    time.sleep(lead_s)
                on_key.put(payload)
            flood_seconds = time.monotonic() - flood_started
            on_key.undeclare()
            rogue = session.declare_publisher(keys.pred(ROGUE_KEY), congestion_control=zenoh.CongestionControl.BLOCK)
            for payload in flood[:ROGUE_PACKETS]:
                rogue.put(payload)
            rogue.undeclare()
            # the session stays open until the run ends: closing it at once can drop puts still queued
            stdout, stderr = run.communicate(timeout=120.0)
        finally:
            session.close()
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    result = subprocess.CompletedProcess(command, run.returncode, stdout, stderr)
    return AttackedRun(result, out, sender, attacks, len(flood), flood_seconds, ROGUE_PACKETS)
