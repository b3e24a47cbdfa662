"""``network.namespaces``: a run across real kernel network stacks.

Every agent gets a network namespace of its own, and so do the world, the monitor and the
recorder, which share one (the "core"). Each namespace is joined by a veth pair to a bridge in
the run's namespace, and the supervisor reaches it through one more veth (its uplink, the hub's
address). Every agent's link can then be impaired in the kernel, in both directions: ``loss``
(nftables, in the bridge: packets lost on the way, as on a lossy radio), ``rate`` (tbf, on
both ends of its veth), ``delay`` and ``jitter`` (in the bridge too: iptables' NFQUEUE hands
each of the agent's packets to the run's delay hold, swarm.engines.processes.hold, which
gives it back later). The emulated ``[links]`` still apply on top.

Each namespace is held by a small process (``setpriv --pdeathsig KILL unshare --net``), so the
namespaces, their veths and their nftables and iptables rules go with it; the delay hold dies
with the supervisor too. They are gone when the run ends, however it ends, a SIGKILL of the
supervisor included. Addresses are only those of the run's own subnet, inside namespaces the
run makes (and the uplink's root end).
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass, field

from swarm.errors import RunFailure

Name = tuple[str, int]

#: The roles that share the core namespace; the viewer stays in the supervisor's (it streams
#: to a Rerun viewer there, on loopback).
CORE = ("world", "monitor", "recorder")
TOOLS = {"ip": "iproute2", "nft": "nftables", "tc": "iproute2", "setpriv": "util-linux",
         "unshare": "util-linux", "nsenter": "util-linux", "iptables": "iptables",
         "iptables-restore": "iptables", "sysctl": "procps"}
#: The delay hold's program (standard library only: run as a script, no package import).
HOLD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "hold.py")
#: Packets each queue of the delay hold may hold at once; beyond, the kernel drops them and
#: counts them (``packets``: ``..._overflow``).
HOLD_MAXLEN = 16384
#: How long [s] the delay hold has to say what it did once told to stop.
HOLD_STOP_S = 5.0
#: The two ways of an agent's link, as its packet counters name them.
WAYS = ("from_agent", "to_agent")
#: What the bridge counts of each port's packets each way: all, the IPv4 ones (those the delay
#: hold can hold), the UDP ones, the ones network.loss dropped.
KINDS = ("", "_ipv4", "_udp", "_dropped")


def problem(cfg: dict) -> str | None:
    """Why this machine cannot make the run's namespaces, or None (Linux, root, the tools,
    and for a delay the kernel's netfilter queue)."""
    if sys.platform != "linux":
        return "network.namespaces = true needs Linux (network namespaces)"
    if os.geteuid() != 0:
        return "network.namespaces = true needs root (it makes network namespaces and veths)"
    wanted = ["ip", "setpriv", "unshare", "nsenter"]
    links = [impairment(cfg, i) for i in range(len(cfg["agents"]))]
    if any(link["loss"] > 0 for link in links):
        wanted.append("nft")
    if any(link["rate"] > 0 for link in links):
        wanted.append("tc")
    delayed = any(_delayed(link) for link in links)
    if delayed:
        wanted += ["iptables", "iptables-restore", "sysctl"]
    for tool in wanted:
        if shutil.which(tool) is None:
            return f"network.namespaces = true needs {tool} ({TOOLS[tool]} package), not found"
    if delayed:
        refused = nfqueue_problem()
        if refused:
            return ("network.delay and network.jitter need iptables' NFQUEUE target on the "
                    f"bridge's ports, which this machine refused: {refused}")
    return None


def _delayed(link: dict) -> bool:
    return link["delay"] > 0 or link["jitter"] > 0


def nfqueue_problem() -> str:
    """Why the kernel cannot hand a bridged packet to a netfilter queue ('' if it can): the
    rule the delay hold needs, and the hold's binding of a queue, in a throwaway namespace."""
    rule = ("iptables -w -t mangle -A POSTROUTING -m physdev --physdev-out lo -j NFQUEUE "
            "--queue-num 0")  # (-w: wait for the xtables lock rather than fail on it)
    probe = subprocess.run(["unshare", "--net", "--", "sh", "-c",
                            f'{rule} && exec "$0" -I "$1" --probe', sys.executable, HOLD],
                           capture_output=True, text=True)
    return "" if probe.returncode == 0 else (probe.stderr.strip() or f"exit {probe.returncode}")


def queue(index: int, way: str) -> int:
    """The delay hold's queue for agent ``index``'s packets ``way`` ('from_agent',
    'to_agent')."""
    return 2 * index + (way == "to_agent")


def impairment(cfg: dict, index: int) -> dict:
    """Agent ``index``'s kernel link: [network] with its agents[k].network on top."""
    net = cfg["network"]
    own = cfg["agents"][index].get("network", {})
    return {key: own.get(key, net[key]) for key in ("loss", "rate", "delay", "jitter")}


@dataclass
class Holder:
    """A namespace, held by a process: it exists as long as the process does."""

    proc: subprocess.Popen

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def enter(self) -> list[str]:
        """The prefix that runs a command inside the namespace."""
        return ["nsenter", f"--net=/proc/{self.pid}/ns/net", "--"]


def _hold() -> Holder:
    """A fresh network namespace, its holder killed by the kernel if this process dies. The
    holder says 'ready' once it is inside (a line on its stdout: no polling). It is in a
    process group of its own: a Ctrl-C at the terminal must not end the run's namespaces
    before the run's own stop, which still crosses them."""
    proc = subprocess.Popen(["setpriv", "--pdeathsig", "KILL", "--", "unshare", "--net", "--",
                             "sh", "-c", "echo ready; exec sleep infinity"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, process_group=0)
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        proc.wait()
        raise RunFailure(f"network namespaces: cannot make one: {proc.stderr.read().strip()}")
    return Holder(proc)


def _sh(args: list[str], stdin: str | None = None) -> None:
    done = subprocess.run(args, input=stdin, capture_output=True, text=True)
    if done.returncode != 0:
        command = " ".join(args[args.index("--") + 1:] if "--" in args else args)
        raise RunFailure(f"network namespaces: {command} failed: "
                         f"{done.stderr.strip() or done.returncode}")


@dataclass
class RunNetwork:
    """The namespaces of one run (``up``), their addresses, and their end (``down``)."""

    cfg: dict
    subnet: ipaddress.IPv4Network = field(default_factory=lambda: _subnet())
    tag: str = field(default_factory=lambda: secrets.token_hex(3))
    holders: dict[str, Holder] = field(default_factory=dict)
    #: the delay hold (network.delay, network.jitter), if an agent's link has a delay
    hold: subprocess.Popen | None = None

    @property
    def uplink(self) -> str:
        """The supervisor's end of its veth into the run's bridge (the one interface the run
        adds to this namespace)."""
        return f"swarm{self.tag}"

    def host(self, name: Name) -> str:
        """The address a process listens on: the uplink's for the supervisor, the core's for
        the world, monitor and recorder, its own for each agent."""
        role, ident = name
        if role == "supervisor" or role == "viewer":
            return str(self.subnet[1])
        if role in CORE:
            return str(self.subnet[2])
        return str(self.subnet[10 + ident])

    def enter(self, name: Name) -> list[str]:
        """The command prefix that puts process ``name`` in its namespace ([] for the root)."""
        role, ident = name
        if role in ("supervisor", "viewer"):
            return []
        return self.holders["core" if role in CORE else f"agent{ident}"].enter

    def up(self) -> None:
        """Make the namespaces, the bridge, the veths, the addresses and the impairments."""
        n = len(self.cfg["agents"])
        try:
            for name in ("run", "core", *(f"agent{i + 1}" for i in range(n))):
                self.holders[name] = _hold()
            self._links(n)
            self._lose(n)
            for i in range(n):
                self._impair(i)
            self._delay(n)
        except BaseException:
            self.down()
            raise

    def _links(self, n: int) -> None:
        run = self.holders["run"].pid
        prefix = self.subnet.prefixlen
        links = [f"link add {self.uplink} type veth peer name uplink netns {run}"]
        members = [("core", self.subnet[2])] + [(f"agent{i + 1}", self.subnet[11 + i])
                                                for i in range(n)]
        for k, (name, _) in enumerate(members):
            links.append(f"link add eth0 netns {self.holders[name].pid} type veth peer name "
                         f"p{k} netns {run}")
        _sh(["ip", "-batch", "-"], "\n".join(links) + "\n")
        _sh(["ip", "addr", "add", f"{self.subnet[1]}/{prefix}", "dev", self.uplink])
        _sh(["ip", "link", "set", self.uplink, "up"])
        bridge = ["link add br0 type bridge", "link set br0 up", "link set uplink master br0",
                  "link set uplink up", "link set lo up"]
        bridge += [f"link set p{k} master br0\nlink set p{k} up" for k in range(len(members))]
        _sh([*self.holders["run"].enter, "ip", "-batch", "-"], "\n".join(bridge) + "\n")
        for name, address in members:
            _sh([*self.holders[name].enter, "ip", "-batch", "-"],
                f"addr add {address}/{prefix} dev eth0\nlink set eth0 up\nlink set lo up\n"
                + self._route("eth0", address))
        if self.cfg["network"]["rto_min"] > 0:
            _sh(["ip", "-batch", "-"], self._route(self.uplink, self.subnet[1]))

    def _route(self, dev: str, address) -> str:
        """network.rto_min: the run's route through ``dev`` with TCP's retransmission floor
        lowered and quick ACKs on (a lost segment is sent again after rto_min, not 200 ms)."""
        rto = self.cfg["network"]["rto_min"]
        if rto <= 0:
            return ""
        return (f"route replace {self.subnet} dev {dev} proto kernel scope link src {address} "
                f"rto_min {rto * 1e3:g}ms quickack 1\n")

    def _lose(self, n: int) -> None:
        """network.loss: each agent's packets dropped in transit, in the run's bridge, as it
        forwards them from and to the agent's port (both directions), with counters of what
        crossed, how much of it was UDP (network.protocol), and what was dropped
        (``packets``). Never in the sending namespace: a packet that its own host drops (an
        nftables rule on its output hook) is to TCP local congestion, which it waits at least
        200 ms to retry whatever rto_min says (tcp_probe0_base); one lost on the way is a
        loss, which rto_min and fast retransmits recover (docs/network.md)."""
        coin = "numgen random mod 1000000 <"  # the kernel's coin, per packet
        chains = {"from_agents": ("prerouting", "iifname"),
                  "to_agents": ("postrouting", "oifname")}
        text = "table bridge swarm {\n"
        for chain, (hook, match) in chains.items():
            text += f"  chain {chain} {{\n    type filter hook {hook} priority 0;\n"
            for i in range(n):
                port = f'{match} "p{i + 1}"'
                text += (f"    {port} counter\n    {port} meta protocol ip counter\n"
                         f"    {port} meta l4proto udp counter\n")
                loss = impairment(self.cfg, i)["loss"]
                if loss > 0:
                    text += f"    {port} {coin} {int(round(loss * 1_000_000))} counter drop\n"
            text += "  }\n"
        _sh([*self.holders["run"].enter, "nft", "-f", "-"], text + "}\n")

    def packets(self) -> dict[str, dict[str, int]] | None:
        """What crossed each agent's port of the bridge, by agent id: ``from_agent`` and
        ``to_agent`` packets, and of those the ``..._ipv4`` ones (ARP and IPv6's link-local
        traffic are the others), the ``..._udp`` ones (network.protocol), the
        ``..._dropped`` (network.loss), the ``..._held`` (network.delay, network.jitter) and
        the ``..._overflow`` (dropped by the hold's full queue); None if the kernel's
        counters cannot be read (the run's namespace or its delay hold is gone)."""
        counts: dict[str, dict[str, int]] = {}
        try:
            shown = subprocess.run([*self.holders["run"].enter, "nft", "-j", "list", "table",
                                    "bridge", "swarm"], capture_output=True, text=True,
                                   timeout=30)
            for item in json.loads(shown.stdout)["nftables"]:
                if "rule" not in item:
                    continue
                rule = item["rule"]
                expr = rule["expr"]
                port = next(e["match"]["right"] for e in expr if "match" in e)
                packets = next(e["counter"]["packets"] for e in expr if "counter" in e)
                what = "from_agent" if rule["chain"] == "from_agents" else "to_agent"
                keys = [e["match"]["left"].get("meta", {}).get("key") for e in expr
                        if "match" in e]
                if any("drop" in e for e in expr):
                    what += "_dropped"
                elif "l4proto" in keys:  # the port's udp packets
                    what += "_udp"
                elif "protocol" in keys:  # its IPv4 packets
                    what += "_ipv4"
                counts.setdefault(port[1:], {f"{way}{kind}": 0 for way in WAYS
                                             for kind in KINDS})[what] = int(packets)
        except (OSError, KeyError, ValueError, TypeError, AttributeError, StopIteration,
                subprocess.TimeoutExpired):
            return None  # not what this run wrote: no reading rather than a wrong one
        held = self.held()
        if held is None:
            return None
        for ident, c in counts.items():
            index = int(ident) - 1
            delayed = _delayed(impairment(self.cfg, index))
            for way in WAYS:
                q = queue(index, way)
                if delayed and q not in held:
                    return None  # (the hold is gone: its counters went with it)
                c[f"{way}_held"], c[f"{way}_overflow"] = held.get(q, (0, 0))
        return counts

    def _impair(self, index: int) -> None:
        """Agent ``index``'s rate as [network] says, on both ends of its veth."""
        link = impairment(self.cfg, index)
        inside = self.holders[f"agent{index + 1}"].enter
        for enter, dev in ((inside, "eth0"), (self.holders["run"].enter, f"p{index + 1}")):
            qdisc = _qdisc(link)
            if qdisc:
                _sh([*enter, "tc", "qdisc", "add", "dev", dev, "root", *qdisc])

    def _delay(self, n: int) -> None:
        """network.delay and network.jitter: each delayed agent's packets, as the bridge
        forwards them from its port (prerouting) and to it (postrouting), go to the delay
        hold's queue for that agent and way (iptables' NFQUEUE), which gives them back
        later. A queued packet with no hold bound is dropped: the hold binds first."""
        queues: dict[str, list[float]] = {}
        rules = []
        for i in range(n):
            link = impairment(self.cfg, i)
            if not _delayed(link):
                continue
            for way, chain, match in (("from_agent", "PREROUTING", "--physdev-in"),
                                      ("to_agent", "POSTROUTING", "--physdev-out")):
                q = queue(i, way)
                queues[str(q)] = [link["delay"], link["jitter"]]
                rules.append(f"-A {chain} -m physdev {match} p{i + 1} -j NFQUEUE "
                             f"--queue-num {q}")
        if not rules:
            return
        run = self.holders["run"].enter
        _sh([*run, "sysctl", "-q", "-w", "net.bridge.bridge-nf-call-iptables=1"])
        spec = {"queues": queues, "maxlen": HOLD_MAXLEN, "seed": self.cfg["run"]["seed"]}
        # a process group of its own: a signal to the supervisor's group (Ctrl-C, a
        # `timeout`, a kill of the group) must not end it before the run's own stop, which
        # needs it. Not a session of its own: the scheduler would give that session as much
        # of the machine as the whole run's (autogroups), and the run less (measured: the
        # hold took 40 % of a core, not 26 %, and twice the world's ticks were late)
        self.hold = subprocess.Popen(["setpriv", "--pdeathsig", "KILL", "--", *run,
                                      sys.executable, "-I", HOLD, json.dumps(spec)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, process_group=0)
        if self.hold.stdout.readline().strip() != "ready":
            self.hold.wait()
            raise RunFailure("network namespaces: the delay hold did not start: "
                             f"{self.hold.stderr.read().strip() or self.hold.returncode}")
        _sh([*run, "iptables-restore", "-w", "--noflush"],
            "*mangle\n" + "\n".join(rules) + "\nCOMMIT\n")

    def check(self) -> str:
        """Why the run's network stopped working ('' while it works): the delay hold
        exited, and every packet of a delayed agent is dropped from then on."""
        hold = self.hold
        if hold is None or hold.poll() is None:
            return ""
        said = hold.stderr.read().strip() if hold.stderr and not hold.stderr.closed else ""
        code = hold.returncode
        how = (f"was killed by {signal.Signals(-code).name}" if code < 0
               else f"exited with code {code}")
        return (f"the delay hold (pid {hold.pid}) {how} during the run"
                f"{': ' + said if said else ''}; the delayed agents' packets were dropped "
                "from then on")

    def stop_hold(self) -> dict | None:
        """Stop the delay hold (SIGTERM) and return what it did: ``cpu_s``, the time it ran
        on a CPU as the scheduler counts it (its system time includes the rest of each
        packet's path through the kernel, which it runs when it gives the packet back), and
        its own count of the packets it gave back and how late past their due time
        (``released``, ``late_s``). None without a hold, or if it cannot say (gone, or no
        answer within HOLD_STOP_S)."""
        hold = self.hold
        if hold is None or hold.poll() is not None:
            return None
        try:
            with open(f"/proc/{hold.pid}/schedstat") as f:
                cpu = int(f.read().split()[0]) / 1e9
            hold.terminate()
            said = json.loads(hold.communicate(timeout=HOLD_STOP_S)[0].splitlines()[-1])
            return {"cpu_s": cpu, "released": int(said["released"]),
                    "late_s": {q: float(said["late_s"][q]) for q in ("p50", "p99", "max")}}
        except (OSError, ValueError, IndexError, KeyError, TypeError,
                subprocess.TimeoutExpired):
            return None  # (down() ends it all the same)

    def held(self) -> dict[int, tuple[int, int]] | None:
        """What each queue of the delay hold took and dropped (it was full, or the hold
        fell behind), by queue: (held, dropped), as the kernel counts them; {} without a
        hold, None if the counters cannot be read."""
        if self.hold is None:
            return {}
        try:
            shown = subprocess.run([*self.holders["run"].enter, "cat",
                                    "/proc/net/netfilter/nfnetlink_queue"],
                                   capture_output=True, text=True, timeout=30).stdout
            counts = {}
            for line in shown.splitlines():
                # queue, port id, queued now, copy mode, range, dropped (full), user dropped
                # (its notice undelivered, after it got its id), last id
                f = [int(x) for x in line.split()]
                counts[f[0]] = (f[7] - f[6], f[5] + f[6])
        except (OSError, ValueError, IndexError, subprocess.TimeoutExpired):
            return None
        return counts

    def describe(self) -> dict:
        """summary.json's ``network``: the subnet and each agent's kernel link."""
        return {"subnet": str(self.subnet),
                "agents": {str(i + 1): impairment(self.cfg, i)
                           for i in range(len(self.cfg["agents"]))}}

    def down(self) -> None:
        """End every holder: its namespace, veths and tables go with it (the kernel frees a
        namespace a moment later: the uplink, the one veth end in this namespace, is deleted
        here first, so that nothing of the run is left when this returns)."""
        subprocess.run(["ip", "link", "del", self.uplink], capture_output=True)
        # the hold first: it is inside the run's namespace, which it would keep
        for proc in [self.hold] * (self.hold is not None) + [h.proc for h in
                                                             self.holders.values()]:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            for pipe in (proc.stdout, proc.stderr):
                if pipe is not None:
                    pipe.close()
        self.hold = None
        self.holders.clear()


def _qdisc(link: dict) -> list[str]:
    """The tc qdisc of a link's rate: tbf (none without a rate)."""
    if link["rate"] > 0:
        # a bucket of at least one full packet, and 50 ms of queue before the kernel drops
        burst = max(1600, int(link["rate"] / 8 / 100))
        return ["tbf", "rate", f"{link['rate']:g}bit", "burst", str(burst), "latency", "50ms"]
    return []


def _subnet() -> ipaddress.IPv4Network:
    """A /16 under 10.0.0.0/8 that no route or address of this machine uses (the run's own)."""
    routes = subprocess.run(["ip", "-4", "route", "show", "table", "all"],
                            capture_output=True, text=True).stdout
    used = []
    for word in routes.split():
        try:
            net = ipaddress.ip_network(word, strict=False)
        except ValueError:
            continue
        if net.version == 4 and net.prefixlen > 0:
            used.append(net)
    while True:
        net = ipaddress.ip_network(f"10.{secrets.randbelow(200) + 30}.0.0/16")
        if not any(net.overlaps(u) for u in used):
            return net
