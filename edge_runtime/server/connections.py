"""Bounded connections for the status server: it shares the loop's process and its file descriptors.

uvicorn keeps a connection open for as long as its client takes to send a request head, and
accepts as many as the descriptor limit allows, so a thousand idle, half-sent requests leave the
run without descriptors for its own files. Here each connection waiting for a request head (a new
one, or one kept alive after a response) is closed after `head_timeout_s`, and past
`max_connections` an idle one is closed to make room: first one kept alive after its answer, then
one that sent part of a head, then one that has sent nothing yet, the longest idle first in each.
A new client (a stop request) always gets in, while streams and requests in progress are never
cut, and a client whose request the kernel holds unread is reset only when nothing else is left.
`connection_cap` keeps a reserve of descriptors for the run under the process's limit.
"""

from __future__ import annotations

import resource
import time

import psutil
from uvicorn.protocols.http.h11_impl import H11Protocol

RESERVED_FDS = 256  # MJCF, logs, the renderer's pipes, the camera, recordings


def connection_cap(wanted: int, reserve: int = RESERVED_FDS) -> tuple[int, str]:
    """How many connections the server may hold, and a note when the descriptor limit lowered it.
    The soft limit is raised toward the hard one first, as far as `wanted + reserve` needs."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    in_use = psutil.Process().num_fds()
    need = in_use + reserve + wanted
    if soft != resource.RLIM_INFINITY and soft < need:
        target = need if hard == resource.RLIM_INFINITY else min(need, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    if soft == resource.RLIM_INFINITY:
        return wanted, ""
    cap = max(8, min(wanted, soft - in_use - reserve))
    note = ""
    if cap < wanted:
        note = f"at most {cap} connections (open-file limit {soft}; {reserve} kept for the run)"
    return cap, note


def bounded_protocol(max_connections: int, head_timeout_s: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol with a request-head timeout and a connection cap (see the module)."""

    class BoundedH11Protocol(H11Protocol):
        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self.waiting_since: float | None = time.monotonic()
            self.room_rank = 2  # 0 kept alive after an answer, 1 part of a head, 2 nothing yet
            self._head_timer = self.loop.call_later(head_timeout_s, self._check_head)
            if len(self.connections) > max_connections:
                self._make_room()

        def _make_room(self) -> None:
            open_ = [c for c in self.connections if not c.transport.is_closing()]  # closed, not yet lost
            if len(open_) <= max_connections:
                return
            idle = [
                c
                for c in open_
                if c is not self and isinstance(c, BoundedH11Protocol) and c.waiting_since is not None
            ]
            victim = min(idle, key=lambda c: (c.room_rank, c.waiting_since)) if idle else self
            victim.transport.close()

        def _check_head(self) -> None:
            if self.transport.is_closing():
                return
            if self.waiting_since is not None and time.monotonic() - self.waiting_since >= head_timeout_s:
                self.transport.close()
                return
            self._head_timer = self.loop.call_later(head_timeout_s / 2, self._check_head)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not None and not self.cycle.response_complete:
                self.waiting_since = None  # a request is being answered (or streamed)
            elif self.room_rank == 2:
                self.room_rank = 1

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self.waiting_since = time.monotonic()
            self.room_rank = 0

        def connection_lost(self, exc) -> None:
            self._head_timer.cancel()
            super().connection_lost(exc)

    return BoundedH11Protocol
