"""Every Zenoh key of a run, under swarm/<run-id>/ so that two runs never hear each other."""

from __future__ import annotations


def prefix(run_id: str) -> str:
    return f"swarm/{run_id}"


def sense(run_id: str) -> str:
    """World -> every agent: the measurements of one control tick (SenseAll)."""
    return f"swarm/{run_id}/world/sense"


def cmd(run_id: str, agent_id: int | str) -> str:
    """Agent -> world: its command (Command)."""
    return f"swarm/{run_id}/agent/{agent_id}/cmd"


def peer(run_id: str, agent_id: int | str) -> str:
    """Agent -> its followers: its input u_i (Peer), for the communicated law."""
    return f"swarm/{run_id}/agent/{agent_id}/u"


def resume(run_id: str, agent_id: int | str) -> str:
    """World -> a restarted agent: where to resume (Resume), the answer to its rejoin request
    (a Control 'rejoin' on its command key)."""
    return f"swarm/{run_id}/agent/{agent_id}/resume"


def frame(run_id: str) -> str:
    """World -> monitor and recorder: ground truth of each tick (Frames)."""
    return f"swarm/{run_id}/world/frame"


def ack(run_id: str, role: str) -> str:
    """A frame consumer (monitor, recorder, viewer) -> world, in lockstep: how many ticks of
    frames it has taken (a Control 'ack'); the world runs at most FRAME_WINDOW ticks ahead."""
    return f"swarm/{run_id}/ack/{role}"


def alerts(run_id: str) -> str:
    """Monitor -> anyone: an edge or a pair crossed the safety distance (JSON)."""
    return f"swarm/{run_id}/monitor/alerts"


def control(run_id: str) -> str:
    """Supervisor or world -> everyone: start and stop (Control)."""
    return f"swarm/{run_id}/ctl"


def report(run_id: str, role: str, ident: int | str) -> str:
    """A process -> the supervisor: ready, done, error (Report)."""
    return f"swarm/{run_id}/report/{role}/{ident}"


def alive(run_id: str, role: str, ident: int | str) -> str:
    """The liveliness token of one process."""
    return f"swarm/{run_id}/alive/{role}/{ident}"
