"""Two network namespaces joined by a veth pair: two "hosts" on one machine for the multi-host tests
(docs/multi_host.md). Needs root and `ip netns`; everything made here is removed on exit, also on failure, and
no other interface is touched (the veth is created inside the first namespace, never in the host's)."""

from __future__ import annotations

import ipaddress
import itertools
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

PREFIX = "csr2h"  # every namespace made here is named PREFIX-<pid>-<n><a|b>, so stale ones can be told apart
# Private /24s to choose from; one that overlaps a host route is skipped (the namespaces never see the host's
# routes, but an address that also exists on the host would make the logs ambiguous).
CANDIDATE_SUBNETS = ("10.231.77.0/24", "10.231.177.0/24", "172.31.231.0/24", "192.168.231.0/24")
# Fast DDS over UDPv4 only: its default shared-memory transport would carry the data between namespaces
# through /dev/shm, which they share, and never touch the link.
UDP_ONLY = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
COUNTERS = ("rx_bytes", "tx_bytes", "rx_packets", "tx_packets")
_pairs = itertools.count()


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


@dataclass(frozen=True)
class Host:
    """One end of the link: a namespace, its veth end and that end's address."""

    netns: str
    ifname: str
    address: str

    def command(self, argv: list[str]) -> list[str]:
        """argv run inside this namespace (`ip netns exec` execs it: the pid is argv's own)."""
        return ["ip", "netns", "exec", self.netns, *argv]

    def counters(self) -> dict[str, int]:
        """The veth end's byte and packet counters, from sysfs as this namespace sees it."""
        paths = [f"/sys/class/net/{self.ifname}/statistics/{c}" for c in COUNTERS]
        out = subprocess.run(self.command(["cat", *paths]), capture_output=True, text=True, check=True)
        return dict(zip(COUNTERS, (int(v) for v in out.stdout.split()), strict=True))

    def interfaces(self) -> set[str]:
        return {
            line.split()[0].split("@")[0] for line in ip("-n", self.netns, "-br", "link").stdout.splitlines()
        }

    def route_dev(self, address: str) -> str:
        """The interface this namespace sends to `address` on."""
        words = ip("-n", self.netns, "route", "get", address).stdout.split()
        return words[words.index("dev") + 1]

    def pids(self) -> list[int]:
        return [int(p) for p in ip("netns", "pids", self.netns, check=False).stdout.split()]


def sysctl(host: Host, setting: str, check: bool = True) -> None:
    """Set a per-namespace sysctl inside the host's namespace."""
    subprocess.run(host.command(["sysctl", "-qw", setting]), check=check, capture_output=True, timeout=30)


def netns_unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can), found by making and removing one."""
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2)"
    probe = f"{PREFIX}-{os.getpid()}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def free_subnet() -> ipaddress.IPv4Network:
    """The first candidate subnet that overlaps no route of the host."""
    routes = []
    for line in ip("-4", "route", "show", "table", "all").stdout.splitlines():
        for word in line.split()[:2]:  # the destination, after a route type (local, broadcast, blackhole...)
            try:
                routes.append(ipaddress.ip_network(word, strict=False))
                break
            except ValueError:
                continue
    for candidate in map(ipaddress.IPv4Network, CANDIDATE_SUBNETS):
        if not any(candidate.overlaps(r) for r in routes):
            return candidate
    raise RuntimeError(f"every candidate subnet overlaps a host route: {CANDIDATE_SUBNETS}")


def remove_stale_namespaces() -> None:
    """Namespaces this module made in a process that is gone (killed before its cleanup ran)."""
    for line in ip("netns", "list", check=False).stdout.splitlines():
        name = line.split()[0]
        parts = name.split("-")
        if (
            len(parts) == 3
            and parts[0] == PREFIX
            and parts[1].isdigit()
            and not Path(f"/proc/{parts[1]}").exists()
        ):
            _delete_namespace(name)


def _delete_namespace(name: str) -> None:
    """Kill what still runs inside (only what a test started there), then delete it; its veth end goes too."""
    pids = [int(p) for p in ip("netns", "pids", name, check=False).stdout.split()]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        while any(Path(f"/proc/{p}").exists() for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
    ip("netns", "del", name, check=False)


def namespace_exists(name: str) -> bool:
    return any(line.split()[0] == name for line in ip("netns", "list", check=False).stdout.splitlines())


@contextmanager
def veth_pair(multicast: bool = True) -> Iterator[tuple[Host, Host]]:
    """Two fresh namespaces, lo up in each, joined by a veth pair with a private address per end. With
    `multicast`, a 224.0.0.0/4 route on each end (DDS's SPDP multicast goes over the link); without, the veth
    ends have multicast off and no socket in either namespace may join a multicast group, so only unicast
    (static peers, a discovery server) can discover."""
    remove_stale_namespaces()
    subnet = free_subnet()
    first, second = (str(a) for a in itertools.islice(subnet.hosts(), 2))
    n = next(_pairs)
    hosts = (Host(f"{PREFIX}-{os.getpid()}-{n}a", "csr-veth-a", first),
             Host(f"{PREFIX}-{os.getpid()}-{n}b", "csr-veth-b", second))  # fmt: skip
    made: list[str] = []
    try:
        for host in hosts:
            ip("netns", "add", host.netns)
            made.append(host.netns)
        a, b = hosts
        ip("-n", a.netns, "link", "add", a.ifname, "type", "veth", "peer", "name", b.ifname, "netns", b.netns)
        for host in hosts:
            ip("-n", host.netns, "link", "set", "lo", "up")
            # IPv4 only on the link: the kernel's IPv6 neighbour and router messages would blur the counters.
            sysctl(host, f"net.ipv6.conf.{host.ifname}.disable_ipv6=1", check=False)  # no IPv6: nothing to do
            ip("-n", host.netns, "addr", "add", f"{host.address}/{subnet.prefixlen}", "dev", host.ifname)
            if multicast:
                ip("-n", host.netns, "link", "set", "dev", host.ifname, "multicast", "on", "up")
                ip("-n", host.netns, "route", "add", "224.0.0.0/4", "dev", host.ifname)
            else:
                # The flag alone stops nothing, nor does a blackhole route: Fast DDS names the interface of
                # its multicast sends (IP_MULTICAST_IF), which needs no route, and a veth delivers them. No
                # socket may join a group, so none is received.
                ip("-n", host.netns, "link", "set", "dev", host.ifname, "multicast", "off", "up")
                sysctl(host, "net.ipv4.igmp_max_memberships=0")
        deadline = time.monotonic() + 10.0
        while "LOWER_UP" not in ip("-n", b.netns, "link", "show", b.ifname).stdout:
            if time.monotonic() > deadline:
                raise RuntimeError(f"veth {a.ifname}/{b.ifname} did not come up")
            time.sleep(0.05)
        yield hosts
    finally:
        for name in made:
            _delete_namespace(name)
        left = [name for name in made if namespace_exists(name)]
        if left:
            warnings.warn(f"network namespaces not removed: {left}", stacklevel=2)


def netns_ros_env(
    base: dict[str, str], domain_id: int, discovery: str, static_peers: str = ""
) -> dict[str, str]:
    """The environment of ROS processes in a namespace: `discovery` as ROS_AUTOMATIC_DISCOVERY_RANGE, the
    static peers (ROS_STATIC_PEERS, ';'-separated), Fast DDS on UDPv4 only."""
    env = dict(base)
    for key in (
        "ROS_LOCALHOST_ONLY",
        "ROS_STATIC_PEERS",
        "ROS_DISCOVERY_SERVER",
        "FASTRTPS_DEFAULT_PROFILES_FILE",
    ):
        env.pop(key, None)
    env.update(UDP_ONLY, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE=discovery)
    if static_peers:
        env["ROS_STATIC_PEERS"] = static_peers
    return env


def shm_mappings(pid: int) -> list[str]:
    """Fast DDS shared-memory segments (/dev/shm/fastrtps_*) a process has mapped: none when UDP-only."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return []
    return sorted({line.split()[-1] for line in maps.splitlines() if "/dev/shm/fastrtps" in line})


DISCOVERY_PORT = 11811  # Fast DDS's default discovery-server port


def server_env(env: dict[str, str]) -> dict[str, str]:
    """`env` for the wheels' fast-discovery-server: its RPATH names a folder that is not where the wheel
    installs its libraries (site-packages/ros_fastrtps.libs), so the loader is told."""
    libs = [
        str(Path(sys.prefix) / "lib"),
        *map(str, Path(sys.prefix).glob("lib/python3*/site-packages/ros_fastrtps.libs")),
    ]
    return {**env, "LD_LIBRARY_PATH": ":".join([*libs, env.get("LD_LIBRARY_PATH", "")]).rstrip(":")}


def discovery_server_command() -> list[str] | None:
    """The Fast DDS discovery server of this environment, if it runs here (None: it does not)."""
    binary = Path(sys.executable).parent / "fast-discovery-server"
    if not binary.is_file():
        return None
    probe = subprocess.run(
        [str(binary), "--help"], env=server_env(dict(os.environ)), capture_output=True, timeout=30
    )
    return [str(binary)] if b"Usage" in probe.stdout + probe.stderr else None
