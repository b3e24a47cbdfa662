"""The world's frames on their key, as both engines send them: a few ticks per message in
lockstep, one per tick in realtime (through a thread of their own over Zenoh), then the end."""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable

from swarm import strict_json
from swarm.wire.messages import Control, Frame, Frames, Message

#: Lockstep sends the monitor and recorder this many frames per message (or what 20 ms of wall
#: time gathered): one put and one decode instead of 32 on a 2-core machine's busiest path.
FRAMES_PER_MESSAGE = 32
FRAME_FLUSH_S = 0.02


class FrameOutput:
    """Frames joined into Frames messages of at most ``most`` ticks (the last tick of the run,
    or FRAME_FLUSH_S of wall time, flushes), sent with ``send``; ``end`` flushes and sends the
    run's end with ``close`` (default ``send``)."""

    def __init__(self, send: Callable[[Message], None], most: int, ticks: int,
                 close: Callable[[Message], None] | None = None):
        self.send, self.close = send, close or send
        self.most, self.last = most, ticks - 1
        self.pending: list[Frame] = []
        self.since = 0.0

    def add(self, frame: Frame) -> None:
        if not self.pending:
            self.since = time.monotonic()
        self.pending.append(frame)
        if (len(self.pending) >= self.most or frame.tick >= self.last
                or time.monotonic() - self.since > FRAME_FLUSH_S):
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.send(Frames.join(self.pending))
            self.pending = []

    def end(self, tick: int) -> Control:
        """The frames so far, then the end at ``tick`` (never dropped), so that a consumer
        keeps every tick the world made however the run ends; returns the end message."""
        self.flush()
        end = Control("end", strict_json.dumps({"tick": tick}))
        self.close(end)
        return end


class FrameSender:
    """Realtime frames put on the wire by a thread of their own, through a queue of at most
    ``capacity`` messages: a consumer that is behind blocks that thread (the put waits, as in
    lockstep), never the world's clock; what does not fit in the queue meanwhile (a consumer
    stalled for seconds) is dropped here, counted, and seen missing by the consumers."""

    def __init__(self, put: Callable[[bytes], None], capacity: int):
        self.put = put
        self.queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.dropped = 0
        self.thread = threading.Thread(target=self._run, name="frames", daemon=True)
        self.thread.start()

    def __call__(self, payload: bytes) -> None:
        try:
            self.queue.put_nowait(payload)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while (payload := self.queue.get()) is not None:
            try:
                self.put(payload)
            except Exception:  # the session is closing: nothing more can go out
                return

    def close(self, last: bytes) -> None:
        """Send ``last`` after everything queued, then end the thread once it is all out."""
        self.queue.put(last)
        self.queue.put(None)
        self.thread.join()
