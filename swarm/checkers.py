"""The checkers a config's schema is built of (swarm.config.SCHEMA): numbers with bounds,
choices, text, 3-vectors, names, Zenoh endpoints and tables of them; each takes (key path,
value) and returns the value or raises ConfigError naming the key, what was expected and what
was found."""

from __future__ import annotations

import ipaddress
import math
import re
from dataclasses import dataclass
from typing import Any, Callable

from swarm.text import clip

REQUIRED = object()


class ConfigError(ValueError):
    """A user mistake in a config, a sweep file or an override; str() is the whole message."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


def _finite(x: Any) -> bool:
    """math.isfinite that also says no to integers too large for a float."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _show(value: Any) -> str:
    if isinstance(value, str):
        return clip(repr(value))
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, bool):
        return str(value).lower()
    text = str(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer"
    return text if len(text) <= 60 else text[:57] + "..."


# ---- names and endpoints: what becomes part of a Zenoh key, a path or a socket address --------

#: A run's name: part of its Zenoh keys (swarm/<name>-<hex>/...) and of its default folder
#: (runs/<name>-<time>), so neither a key wildcard (* $ ? #), nor a path separator, nor a
#: leading '.' ('..', hidden folders).
NAME_MAX = 64
#: A run id (--run-id): the name and 9 characters more (swarm up's default, <name>-<8 hex>).
RUN_ID_MAX = 80
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


def name_problem(value: Any, limit: int = NAME_MAX) -> str | None:
    """What is wrong with a run name or run id (None if nothing): 'expected ..., got ...'."""
    if isinstance(value, str) and len(value) <= limit and _NAME.fullmatch(value):
        return None
    return (f"expected a name of letters, digits, '.', '_' or '-', not starting with '.', "
            f"at most {limit} characters, got {_show(value)}")


def run_name(path: str, value: Any) -> str:
    problem = name_problem(value)
    if problem:
        raise ConfigError(path, problem)
    return value


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream")
_LABEL = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?")


def _host_ok(host: str) -> bool:
    """An IP literal (IPv6 in brackets) or a host name (RFC 1123 labels)."""
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
            return True
        except ValueError:
            return False
    labels = host.split(".")
    if labels[-1].isascii() and labels[-1].isdigit():  # numeric: it must be an IPv4 address
        try:
            ipaddress.IPv4Address(host)
            return True
        except ValueError:
            return False
    return len(host) <= 253 and all(_LABEL.fullmatch(label) for label in labels)


def endpoint_problem(value: Any, dial: bool = False) -> str | None:
    """What is wrong with a Zenoh endpoint (None if nothing), as 'expected ..., got ...':
    ``<protocol>/<host>:<port>`` (protocol tcp, udp, tls or quic; the host an IP address,
    IPv6 in brackets, or a name; the port 0-65535, 1-65535 to dial) or
    ``unixsock-stream/<path>``, each optionally followed by ``?metadata`` and ``#config``."""
    got = f", got {_show(value)}"
    if not isinstance(value, str):
        return "expected an endpoint string such as tcp/127.0.0.1:7447" + got
    address = value.split("#", 1)[0].split("?", 1)[0]
    proto, sep, rest = address.partition("/")
    if not sep or proto not in ENDPOINT_PROTOCOLS:
        return (f"expected an endpoint <protocol>/<host>:<port> such as tcp/127.0.0.1:7447, "
                f"the protocol one of {', '.join(ENDPOINT_PROTOCOLS)}" + got)
    if proto == "unixsock-stream":
        return None if rest and "\0" not in rest else (
            "expected unixsock-stream/<path of the socket>" + got)
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        return f"expected an endpoint {proto}/<host>:<port> (a port is needed)" + got
    if not _host_ok(host):
        return ("expected a host that is an IP address (IPv6 in brackets, [::1]) or a host "
                "name in the endpoint" + got)
    low = 1 if dial else 0
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and
            low <= int(port) <= 65535):
        return (f"expected a port {low}-65535 in the endpoint"
                + (" (0 picks a free port when listening, it cannot be dialled)" if dial
                   else "") + got)
    return None


def _endpoints(dial: bool) -> Checker:
    def check(path: str, value: Any) -> list[str]:
        if not isinstance(value, list):
            raise ConfigError(path, f"expected a list of endpoint strings such as "
                                    f"[\"tcp/127.0.0.1:7447\"], got {_show(value)}")
        for k, ep in enumerate(value):
            problem = endpoint_problem(ep, dial)
            if problem:
                raise ConfigError(f"{path}[{k}]", problem)
        return list(value)

    return check


# ---- leaf checkers: (path, value) -> normalized value ----------------------------------------

Checker = Callable[[str, Any], Any]


def _bound(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def number(low: float | None = None, *, strict: bool = True, high: float | None = None,
           high_strict: bool = False, integer: bool = False) -> Checker:
    if integer:
        what = "an integer"
    else:
        what = "a number"
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if strict else '>='} {_bound(low)}")
    if high is not None:
        bounds.append(f"{'<' if high_strict else '<='} {_bound(high)}")
    expected = what + (" " + " and ".join(bounds) if bounds else "")

    def check(path: str, value: Any) -> Any:
        ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok_type:
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if not _finite(value) or (integer and abs(value) > 2**63):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if low is not None and (value <= low if strict else value < low):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if high is not None and (value >= high if high_strict else value > high):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        return int(value) if integer else float(value)

    return check


def choice(*options: str) -> Checker:
    def check(path: str, value: Any) -> Any:
        if value not in options:
            listed = " | ".join(repr(o) for o in options)
            raise ConfigError(path, f"expected one of {listed}, got {_show(value)}")
        return value

    return check


def text(path: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(path, f"expected a non-empty string, got {_show(value)}")
    return value


def _vec3(path: str, value: Any, limit: float | None) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in value)
        or not all(_finite(x) for x in value)
        or (limit is not None and not all(abs(x) <= limit for x in value))
    ):
        within = f", each at most {limit:g} in magnitude" if limit is not None else ""
        raise ConfigError(path, f"expected a list of 3 finite numbers{within}, got "
                                f"{_show(value)}")
    return [float(x) for x in value]


def vec3(limit: float) -> Checker:
    """A 3-vector whose every component is at most ``limit`` in magnitude."""
    return lambda path, value: _vec3(path, value, limit)


def unit_vec3(path: str, value: Any) -> list[float]:
    """A direction: any finite non-zero 3-vector, normalized."""
    v = _vec3(path, value, None)
    n = math.sqrt(sum(x * x for x in v))
    if math.isinf(n):  # squares past the largest float (g came out 0): hypot scales them;
        n = math.hypot(*v)  # only here, as its last bit may differ and move every run's g
    if n < 1e-9:
        raise ConfigError(path, f"expected a non-zero direction, got {_show(value)}")
    if abs(n - 1.0) < 1e-12:
        return v  # already unit: normalizing again would move the last bit (not idempotent)
    return [x / n for x in v]


def strings(path: str, value: Any) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(x, str) and x for x in value):
        raise ConfigError(path, f"expected a list of strings, got {_show(value)}")
    return list(value)


def boolean(path: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(path, f"expected true or false, got {_show(value)}")
    return value


def law_spec(path: str, value: Any) -> str:
    """controller.law: "builtin" or a user's law, loaded here (so that a bad one is a config
    error before the start), its file path made absolute (see swarm.law)."""
    from swarm import law

    if value == law.BUILTIN:
        return value
    if not isinstance(value, str) or not value:
        raise ConfigError(path, f"expected \"builtin\", \"path/to/file.py:function\" or "
                                f"\"package.module:function\", got {_show(value)}")
    spec = law.resolve(value)
    try:
        law.load(spec)
    except ValueError as exc:
        raise ConfigError(path, f"{clip(str(exc), 200)} (got {_show(value)})") from None
    return spec


@dataclass(frozen=True)
class Table:
    """A TOML table with known keys: name -> (checker or Table, default or REQUIRED or None).

    A default of None means optional with no value (the key is absent from the result)."""

    fields: dict[str, tuple[Any, Any]]

    def __call__(self, path: str, value: Any) -> dict:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(path, f"expected a table, got {_show(value)}")
        unknown = sorted(set(value) - set(self.fields))
        if unknown:
            known = ", ".join(self.fields)
            raise ConfigError(_join(path, clip(unknown[0])),
                              f"unknown key (known keys here: {known})")
        out: dict[str, Any] = {}
        for key, (check, default) in self.fields.items():
            sub = _join(path, key)
            if key in value:
                out[key] = check(sub, value[key])
            elif default is REQUIRED:
                raise ConfigError(sub, "missing (this key is required)")
            elif isinstance(check, Table) and isinstance(default, dict):
                out[key] = check(sub, default)
            elif default is not None:
                out[key] = default
        return out


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key
