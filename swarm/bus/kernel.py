"""Kernel settings for the network a run's Zenoh links cross (Linux, root): for whoever sets up
the namespaces or interfaces of a run, inside each network namespace (both ends of a link:
each end's TCP retransmits what it sent). docs/network.md has the measurements.

- :func:`tune_route`: a lockstep run waits, at every lost segment, for TCP to send it again.
  Linux waits at least ``rto_min`` (200 ms by default) before a retransmission timeout; a
  route can lower that floor (``rto_min``) and have the receiver acknowledge at once rather
  than delay its ACKs (``quickack``).
- :func:`tune_namespace`: at heavy loss TCP backs off each retransmission exponentially (up to
  120 s apart) and gives up a connection after 6 SYNs or 5 SYN-ACKs; Zenoh dials a peer it
  learnt by gossip only once, so that two processes whose link failed to open stay unlinked.
  Capping the backoff (``tcp_rto_max_ms``, Linux 6.15 on) and allowing more SYNs and SYN-ACKs
  lets the links open and recover.

Neither helps against a packet dropped by the sending host itself (an nftables rule on the
output hook, a full qdisc): TCP takes that for local congestion and waits at least 200 ms,
whatever the route says (tcp_probe0_base in the kernel).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Sequence

__all__ = ["RTO_MIN_MS", "RTO_MAX_MS", "SYN_RETRIES", "route_command", "tune_namespace",
           "tune_route"]

#: The retransmission floor [ms] tune_route sets (Linux's default is 200): a few times a LAN's
#: round trip. Lower gains little: a lost segment still cost 10 to 15 ms on a 250 Hz kernel,
#: whose TCP timers count in 4 ms jiffies (docs/network.md).
RTO_MIN_MS = 2
#: The longest [ms] tune_namespace lets TCP wait between two retransmissions (the kernel's
#: least; its default is 120 000).
RTO_MAX_MS = 1000
#: SYNs and SYN-ACKs tune_namespace lets TCP send before it gives up a connection (Linux: 6
#: and 5): with RTO_MAX_MS, about 20 s of attempts.
SYN_RETRIES = 20


def route_command(route: dict, rto_min_ms: int = RTO_MIN_MS, quickack: bool = True
                  ) -> list[str]:
    """``ip route replace`` arguments that give ``route`` (one entry of ``ip -j route show``)
    the retransmission floor ``rto_min_ms`` and ``quickack``, keeping its other attributes
    (protocol, scope, preferred source, gateway, metric)."""
    if not isinstance(rto_min_ms, int) or isinstance(rto_min_ms, bool) or rto_min_ms < 1:
        raise ValueError(f"rto_min_ms: expected a whole number of ms >= 1, got {rto_min_ms!r}")
    args = ["route", "replace", route["dst"]]
    for key, word in (("gateway", "via"), ("dev", "dev"), ("protocol", "proto"),
                      ("scope", "scope"), ("prefsrc", "src"), ("metric", "metric")):
        if key in route:
            args += [word, str(route[key])]
    args += ["rto_min", f"{rto_min_ms}ms"]
    if quickack:
        args += ["quickack", "1"]
    return args


def tune_route(nsenter_prefix: Sequence[str], subnet: str, dev: str,
               rto_min_ms: int = RTO_MIN_MS, quickack: bool = True) -> list[str]:
    """Lower the TCP retransmission floor to ``rto_min_ms`` and switch on quick ACKs on the
    route to ``subnet`` (e.g. "10.231.7.0/24") through ``dev``, as seen by the commands run
    after ``nsenter_prefix`` (e.g. ``["ip", "netns", "exec", "ns-a"]``, or ``[]`` for this
    namespace). Returns the ``ip`` command it ran; raises RuntimeError with ip's message if
    there is no such route or ip refuses."""
    prefix = list(nsenter_prefix)
    shown = _run(prefix, ["ip", "-j", "route", "show", subnet, "dev", dev])
    routes = [r for r in json.loads(shown or "[]") if r.get("dst") == subnet]
    if not routes:
        raise RuntimeError(f"no route to {subnet} through {dev}")
    args = route_command({"dev": dev, **routes[0]}, rto_min_ms, quickack)
    _run(prefix, ["ip", *args])
    return [*prefix, "ip", *args]


def namespace_settings(rto_max_ms: int = RTO_MAX_MS, syn_retries: int = SYN_RETRIES
                       ) -> dict[str, int]:
    """The sysctls tune_namespace sets: name -> value."""
    return {"net.ipv4.tcp_rto_max_ms": rto_max_ms, "net.ipv4.tcp_syn_retries": syn_retries,
            "net.ipv4.tcp_synack_retries": syn_retries}


def tune_namespace(nsenter_prefix: Sequence[str], rto_max_ms: int = RTO_MAX_MS,
                   syn_retries: int = SYN_RETRIES) -> list[list[str]]:
    """Cap TCP's retransmission backoff at ``rto_max_ms`` and allow ``syn_retries`` SYNs and
    SYN-ACKs in the network namespace the commands after ``nsenter_prefix`` run in (these
    sysctls are the namespace's, for every route: meant for a namespace made for the run).
    A kernel without ``tcp_rto_max_ms`` (before 6.15) keeps its backoff. Returns the commands
    it ran; raises RuntimeError with sysctl's message if one is refused."""
    prefix = list(nsenter_prefix)
    ran = []
    for name, value in namespace_settings(rto_max_ms, syn_retries).items():
        path = "/proc/sys/" + name.replace(".", "/")
        if name.endswith("rto_max_ms") and not _succeeds(prefix, ["test", "-e", path]):
            continue  # (an older kernel)
        cmd = ["sysctl", "-q", "-w", f"{name}={value}"]
        _run(prefix, cmd)
        ran.append([*prefix, *cmd])
    return ran


def _run(prefix: list[str], args: list[str]) -> str:
    """The command's output; RuntimeError with its message if it fails."""
    r = subprocess.run([*prefix, *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r.stdout


def _succeeds(prefix: list[str], args: list[str]) -> bool:
    return subprocess.run([*prefix, *args], capture_output=True, timeout=30).returncode == 0
