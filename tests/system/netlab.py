"""A small network of our own: hosts in network namespaces, joined by veth pairs to a bridge.

Each lab names its namespaces after the test process, so parallel runs do not collide, and
removes everything it made on exit (deleting a namespace deletes its veth ends too). Hosts
use addresses of their own subnet only; multicast is routed onto each host's link, and the
bridge floods it (snooping off), so "a host not in a group receives none of it" is decided
where it should be: at the host's sockets.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

SUBNET = "10.201.{lab}.{host}"
MULTICAST_RANGE = "239.255.0.0/16"
FIRST_LAB_ID, LAB_IDS = 20, 200  # labs 20..219: subnets 10.201.20-219.0/24


class NetLabUnavailable(RuntimeError):
    """This machine will not let us make namespaces (not root, or no netns support)."""


def _run(*command: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, check=check)


@dataclass
class Host:
    namespace: str
    address: str
    device: str = "eth0"

    def command(self, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.namespace, *argv]

    def run(self, *argv: str, check: bool = True) -> subprocess.CompletedProcess:
        return _run(*self.command(*argv), check=check)

    def popen(self, *argv: str, env: dict | None = None, **kwargs) -> subprocess.Popen:
        return subprocess.Popen(self.command(*argv), env=env, **kwargs)

    def python(self, *argv: str, **kwargs) -> subprocess.Popen:
        return self.popen(sys.executable, *argv, **kwargs)

    def drop_incoming(self, percent: int, everything: bool = False) -> None:
        """Random loss of incoming UDP, or of every IP packet (TCP too) when `everything`
        (nftables' numgen; this kernel has no netem)."""
        self.run("nft", "delete", "table", "inet", "cuvr_loss", check=False)
        if percent <= 0:
            return
        which = "" if everything else "meta l4proto udp "
        ruleset = (
            "table inet cuvr_loss {\n chain input {\n"
            "  type filter hook input priority 0;\n"
            f"  {which}numgen random mod 100 < {percent} drop\n }}\n}}\n"
        )
        subprocess.run(self.command("nft", "-f", "-"), input=ruleset, text=True, check=True,
                       capture_output=True)  # fmt: skip

    def limit_rate(self, rate: str, burst: str = "32kbit", latency: str = "400ms") -> None:
        """Outgoing bandwidth limit with a token bucket (tc tbf)."""
        self.run("tc", "qdisc", "replace", "dev", self.device, "root", "tbf", "rate", rate,
                 "burst", burst, "latency", latency)  # fmt: skip


@dataclass
class NetLab:
    host_count: int
    lab_id: int = field(default_factory=lambda: os.getpid() % LAB_IDS + FIRST_LAB_ID)
    hosts: list[Host] = field(default_factory=list)
    bridge_namespace: str = ""

    def __enter__(self) -> NetLab:
        if os.geteuid() != 0:
            raise NetLabUnavailable("network namespaces need root")
        for _ in range(LAB_IDS):  # a lab of another test process may hold this id
            self.bridge_namespace = f"cuvr{self.lab_id}br"
            probe = _run("ip", "netns", "add", self.bridge_namespace, check=False)
            if "exists" not in probe.stderr:
                break
            self.lab_id = (self.lab_id - FIRST_LAB_ID + 1) % LAB_IDS + FIRST_LAB_ID
        if probe.returncode != 0:
            self.bridge_namespace = ""
            raise NetLabUnavailable(f"ip netns add failed: {probe.stderr.strip()}")
        try:
            self._build()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _build(self) -> None:
        bridge = self.bridge_namespace
        _run("ip", "-n", bridge, "link", "set", "lo", "up")
        _run("ip", "-n", bridge, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
        _run("ip", "-n", bridge, "link", "set", "br0", "up")
        for i in range(self.host_count):
            self.hosts.append(self._add_host(i))

    def _add_host(self, i: int) -> Host:
        namespace = f"cuvr{self.lab_id}h{i}"
        outer, inner = f"cv{self.lab_id}h{i}a", f"cv{self.lab_id}h{i}b"
        address = SUBNET.format(lab=self.lab_id, host=i + 1)
        _run("ip", "netns", "add", namespace)
        _run("ip", "link", "add", outer, "type", "veth", "peer", "name", inner)
        _run("ip", "link", "set", outer, "netns", namespace)
        _run("ip", "link", "set", inner, "netns", self.bridge_namespace)
        _run("ip", "-n", self.bridge_namespace, "link", "set", inner, "master", "br0", "up")
        _run("ip", "-n", namespace, "link", "set", outer, "name", "eth0")
        _run("ip", "-n", namespace, "addr", "add", f"{address}/24", "dev", "eth0")
        _run("ip", "-n", namespace, "link", "set", "eth0", "up", "multicast", "on")
        _run("ip", "-n", namespace, "link", "set", "lo", "up")
        _run("ip", "-n", namespace, "route", "add", MULTICAST_RANGE, "dev", "eth0")
        return Host(namespace, address)

    def __exit__(self, *_: object) -> None:
        for host in self.hosts:
            _run("ip", "netns", "del", host.namespace, check=False)
        if self.bridge_namespace:
            _run("ip", "netns", "del", self.bridge_namespace, check=False)
        self.hosts.clear()


REPO = Path(__file__).resolve().parents[2]
