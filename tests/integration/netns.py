"""Several "hosts" on one machine: Linux network namespaces joined by veth pairs on a bridge.

    <prefix>br   the bridge br0 (in its own namespace: nothing of the machine's own network is touched)
    <prefix>h0   10.213.0.1/24 on its veth end, and loopback   (the coordinator)
    <prefix>h1   10.213.0.2/24                                 (a host daemon)
    <prefix>h2   10.213.0.3/24                                 (a host daemon)

The prefix holds the test process's pid, so that two test runs never share a namespace. A
namespace only reaches the others through its veth: taking that link down cuts it off from the
others (its own address and loopback still work inside it), as a real host losing its network.
Processes run inside with `ip netns exec`; `NetnsHosts.close` kills them and deletes every
namespace (their veth ends go with them).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

SUBNET = "10.213.0"


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here (None: they can)."""
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` (apt-get install iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"v2vprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


class NetnsHosts:
    def __init__(self, n_hosts: int = 3) -> None:
        tag = f"v2v{os.getpid()}"
        self.bridge_ns = f"{tag}br"
        self.namespaces = [f"{tag}h{k}" for k in range(n_hosts)]
        self.addresses = [f"{SUBNET}.{k + 1}" for k in range(n_hosts)]
        self.links = [f"v{os.getpid()}h{k}" for k in range(n_hosts)]  # each namespace's veth end (at most 15 characters)
        self.processes: list[tuple[subprocess.Popen[bytes], IO[bytes]]] = []
        self._made: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        for namespace in [self.bridge_ns, *self.namespaces]:
            _ip("netns", "add", namespace)
            self._made.append(namespace)
        _ip("-n", self.bridge_ns, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.bridge_ns, "link", "set", "br0", "up")
        for k, (namespace, link) in enumerate(zip(self.namespaces, self.links, strict=True)):
            port = f"v{os.getpid()}b{k}"
            # made inside the host's namespace, its peer moved to the bridge's: never a link in the machine's own
            _ip("-n", namespace, "link", "add", link, "type", "veth", "peer", "name", port, "netns", self.bridge_ns)
            _ip("-n", self.bridge_ns, "link", "set", port, "master", "br0")
            _ip("-n", self.bridge_ns, "link", "set", port, "up")
            _ip("-n", namespace, "addr", "add", f"{self.addresses[k]}/24", "dev", link)
            _ip("-n", namespace, "link", "set", link, "up")
            _ip("-n", namespace, "link", "set", "lo", "up")

    def popen(self, host: int, args: list[str], log_path: Path) -> subprocess.Popen[bytes]:
        """`python ARGS` inside host `host`'s namespace; stdout and stderr to `log_path`."""
        log_file = open(log_path, "ab")  # noqa: SIM115 -- closed in close()
        process = subprocess.Popen(
            ["ip", "netns", "exec", self.namespaces[host], sys.executable, *args],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        self.processes.append((process, log_file))
        return process

    def set_link(self, host: int, up: bool) -> float:
        """Take host `host`'s link down or up; the wall time (Unix s) right after it was done."""
        _ip("-n", self.namespaces[host], "link", "set", self.links[host], "up" if up else "down")
        return time.time()

    def close(self) -> None:
        for process, _ in self.processes:
            if process.poll() is None:
                process.terminate()
        for process, log_file in self.processes:
            try:
                process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            log_file.close()
        for namespace in reversed(self._made):
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True, check=False)
        self._made.clear()
