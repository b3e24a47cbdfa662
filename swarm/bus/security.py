"""Security for runs across machines: TLS, user/password authentication, access control.

All three are Zenoh's own (its ``transport/link/tls``, ``transport/auth/usrpwd`` and
``access_control`` settings, see :func:`zenoh_settings`); this module turns the config's
``[transport]`` table into the Zenoh settings of one process of a run (docs/security.md sets
up two machines).

- ``[transport.tls]``: ``ca``, ``cert``, ``key``, ``mutual``. Endpoints ``tls/host:port`` use it;
  every process listens and connects with the same certificate (one per machine is the usual
  recipe), and with ``mutual = true`` every peer must present a certificate signed by ``ca``.
- ``[transport.auth]``: ``users``, a file of ``user:password`` lines. Each process signs in as
  its own name (:func:`username`: ``supervisor``, ``world``, ``monitor``, ``recorder``,
  ``agent-<id>``) with the password of its line, and checks its peers against the whole file.
  A session that cannot sign in never joins: nothing it sends arrives.
- ``transport.access_control = true`` (needs ``auth``): each process may publish only on its
  own keys. Every process enforces, on what it receives, a policy per user that denies puts,
  deletes and liveliness tokens on every other process's keys (:func:`acl`), so a session
  signed in as agent 2 cannot command agent 3 nor pose as the world.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

ROLES = ("supervisor", "world", "monitor", "recorder")


def username(role: str, ident: int) -> str:
    return f"agent-{ident}" if role == "agent" else role


def process_names(n: int) -> list[str]:
    return [*ROLES, *(f"agent-{i}" for i in range(1, n + 1))]


def read_users(path: str | Path) -> dict[str, str]:
    """``user:password`` lines (blank lines and # comments skipped); raises ValueError naming
    the line that is not one."""
    users: dict[str, str] = {}
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"line {no}: expected user:password")
        users[user] = password
    return users


def make_users(n: int) -> str:
    """A users file for a run of n agents, with fresh random passwords."""
    import secrets  # here, not at the top: it loads OpenSSL (3 MB) into every process

    return "".join(f"{name}:{secrets.token_urlsafe(18)}\n" for name in process_names(n))


def owned_keys(name: str, n: int) -> list[str]:
    """The key expressions the process ``name`` publishes on (any run id)."""
    if name == "supervisor":
        return ["swarm/*/ctl", "swarm/*/alive/supervisor/**"]
    if name == "world":
        return ["swarm/*/world/**", "swarm/*/agent/*/resume", "swarm/*/report/world/**",
                "swarm/*/alive/world/**"]
    if name == "monitor":
        return ["swarm/*/monitor/**", "swarm/*/ack/monitor", "swarm/*/report/monitor/**",
                "swarm/*/alive/monitor/**"]
    if name == "recorder":
        return ["swarm/*/ack/recorder", "swarm/*/report/recorder/**",
                "swarm/*/alive/recorder/**"]
    i = int(name.split("-")[1])
    return [f"swarm/*/agent/{i}/cmd", f"swarm/*/agent/{i}/u", f"swarm/*/report/agent/{i}",
            f"swarm/*/alive/agent/{i}"]


def acl(n: int) -> dict[str, Any]:
    """Zenoh's access_control settings: each user may not publish on another's keys.

    Deny rules over a default of allow (Zenoh's subjects are the *remote* side of a link, so a
    policy applies to what that peer sends here; egress is left alone)."""
    names = process_names(n)
    rules, subjects, policies = [], [], []
    for name in names:
        others = [k for other in names if other != name for k in owned_keys(other, n)]
        rules.append({"id": f"not-{name}", "permission": "deny", "flows": ["ingress"],
                      "messages": ["put", "delete", "liveliness_token"], "key_exprs": others})
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"rules": [f"not-{name}"], "subjects": [name]})
    return {"enabled": True, "default_permission": "allow", "rules": rules,
            "subjects": subjects, "policies": policies}


def zenoh_settings(cfg: dict, role: str, ident: int) -> dict[str, Any]:
    """The extra Zenoh config entries (key path -> value) of one process of the run."""
    t = cfg.get("transport", {})
    out: dict[str, Any] = {}
    tls = t.get("tls")
    if tls:
        out["transport/link/tls/root_ca_certificate"] = tls["ca"]
        out["transport/link/tls/listen_certificate"] = tls["cert"]
        out["transport/link/tls/listen_private_key"] = tls["key"]
        out["transport/link/tls/enable_mtls"] = tls["mutual"]
        if tls["mutual"]:
            out["transport/link/tls/connect_certificate"] = tls["cert"]
            out["transport/link/tls/connect_private_key"] = tls["key"]
    auth = t.get("auth")
    if auth:
        name = username(role, ident)
        users = read_users(auth["users"])
        out["transport/auth/usrpwd"] = {"user": name, "password": users[name],
                                        "dictionary_file": auth["users"]}
        # Two peers that find each other by gossip both dial by default; with usrpwd the
        # duplicate link is refused (Close INVALID) and the pair can stay unconnected
        # (eclipse-zenoh/zenoh#2577, seen here in 1 of 6 runs): let only the greater zid dial.
        out["scouting/gossip/autoconnect_strategy"] = {
            "peer": {"to_router": "always", "to_peer": "greater-zid"}}
    if t.get("access_control"):
        out["access_control"] = acl(len(cfg["agents"]))
    if t.get("topology") == "sparse":
        # swarm up gave this process every endpoint it must dial (swarm/engines/processes/topology.py): peers
        # it would learn of by gossip are processes it has nothing to exchange with.
        out["scouting/gossip/enabled"] = False
        # zenoh.open() otherwise waits 0.5 s for a peer it dials that is not listening yet
        # (one spawned after it); the wiring handshake is what waits for the routes.
        out["scouting/delay"] = 0
    return out


def loopback(cfg: dict, port: int = 0) -> str:
    """The loopback endpoint for this config: tls/ when [transport.tls] is set, else tcp/."""
    proto = "tls" if cfg.get("transport", {}).get("tls") else "tcp"
    return f"{proto}/127.0.0.1:{port}"


def check_endpoints(cfg: dict, endpoints: list[str]) -> str | None:
    """Why these endpoints cannot be used with this config (a tls/ endpoint without
    [transport.tls]), or None."""
    if not cfg.get("transport", {}).get("tls"):
        for ep in endpoints:
            if ep.startswith("tls/"):
                return (f"endpoint {ep!r} is TLS: expected a [transport.tls] table (ca, cert, "
                        f"key) in the config")
    return None
