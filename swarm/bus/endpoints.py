"""Zenoh endpoints before a session opens them: their parts, and whether this machine can
listen on them and something answers where they dial (probes, each closed at once)."""

from __future__ import annotations

import socket
from collections.abc import Iterable

from swarm.text import clip


def split_endpoint(endpoint: str) -> tuple[str, str, str]:
    """``"tcp/127.0.0.1:7447#options"`` -> ``("tcp", "127.0.0.1", "7447")``; the port is ""
    when the endpoint has none."""
    proto, _, rest = endpoint.split("#")[0].partition("/")
    host, sep, port = rest.rpartition(":")
    return (proto, host, port) if sep else (proto, rest, "")


def listen_problem(option: str, endpoints: Iterable[str]) -> str | None:
    """Why this process cannot listen on one of ``endpoints`` now (a tcp/udp/tls/quic host that
    does not resolve to an address of this machine, a port taken), or None."""
    for ep in endpoints:
        proto, host, port = split_endpoint(ep)
        if proto not in ("tcp", "udp", "tls", "quic"):
            continue
        kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
        try:
            family, kind, _, _, address = socket.getaddrinfo(host.strip("[]"), int(port),
                                                             type=kind)[0]
        except (socket.gaierror, UnicodeError) as exc:
            return (f"{option}: cannot resolve the host of {clip(repr(ep))} "
                    f"({getattr(exc, 'strerror', None) or exc})")
        try:
            with socket.socket(family, kind) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind(address)
        except OSError as exc:
            return f"{option}: cannot listen on {clip(repr(ep))} ({exc.strerror})"
    return None


def dial_problem(option: str, endpoints: Iterable[str], listen: Iterable[str]) -> str | None:
    """Why nothing answers at one of ``endpoints`` (zenoh_bus.unreachable; this process's own
    ``listen`` endpoints aside), or None."""
    from swarm.bus import zenoh_bus

    listen = set(listen)
    for ep in endpoints:
        problem = None if ep in listen else zenoh_bus.unreachable(ep, zenoh_bus.DIAL_WAIT)
        if problem:
            return f"{option}: {problem}"
    return None
