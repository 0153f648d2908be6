"""The client-side asynchronous chunk broker: when to query the next chunk, when to switch to it, and what to hold.

openpi-client's ``ActionChunkBroker`` (``action_chunk_broker.py`` here) executes chunks synchronously: the robot
waits while the next chunk is computed. ``RealtimeChunkBroker`` plans the next chunk while the current one still
executes, for an inference delay of ``delay`` control steps (docs/realtime.md):

- ``"sync"``: query when ``execute`` rows of the current chunk have run; hold the last set-point for the ``delay``
  steps until the new chunk arrives, then run it from its first row (the robot waits);
- ``"naive"``: query ``delay`` steps before the current chunk's ``execute`` rows run out; keep executing it while
  the query is in flight; on arrival switch to the new chunk at the row for the present step (row ``delay`` of
  its executed rows);
- ``"rtc"``: as ``"naive"``, and the query carries the rest of the current chunk (``QueryRequest.prev_actions``,
  in the new chunk's time frame), so the policy freezes the rows that execute during the delay and guides the
  overlap towards it (inference-time or training-time RTC: the policy's choice).

The broker is a per-episode clock (one per robot or simulated environment): each control step call ``poll()``
(a query to send now, or None), ``deliver(chunk, frame)`` with the policy's reply to that query, then ``act()``
(the row to command now, or None: hold the last set-point). A reply is applied exactly ``delay`` steps after its
query, so a simulator that answers at once models an inference that takes ``delay`` control steps.
``frame`` is any value the caller attaches to a chunk (e.g. the wrist pose its relative rows refer to); it comes
back with every row of that chunk and with ``QueryRequest.prev_frame``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

MODES = ("sync", "naive", "rtc")


@dataclasses.dataclass(frozen=True)
class QueryRequest:
    """A query to send at this control step. prev_actions (n, A): rows of the current chunk for the control steps
    of the new chunk's rows 0..n-1 (``"rtc"`` only, else None); prev_frame: that chunk's frame; delay: the control
    steps of it that execute before the reply is applied (to freeze)."""

    prev_actions: np.ndarray | None
    prev_frame: Any
    delay: int


@dataclasses.dataclass
class _Chunk:
    rows: np.ndarray  # (H, A)
    frame: Any
    t_query: int  # the control step its row ``skip`` is meant for
    start: int  # steps after t_query at which it began executing


class RealtimeChunkBroker:
    """Per-episode scheduler of chunk queries and switches (module docstring).

    Args:
      execute: rows of each chunk executed between queries (s; the last is cut where a chunk has fewer rows).
      delay: control steps from a query to the moment its reply is applied (d >= 0).
      mode: ``"sync"``, ``"naive"`` or ``"rtc"``.
      skip: leading rows of a chunk that are not commands (1 for a policy whose chunks start at the present).
    """

    def __init__(self, *, execute: int, delay: int, mode: str, skip: int = 0):
        if mode not in MODES:
            raise ValueError(f"RealtimeChunkBroker: mode must be one of {MODES}, found {mode!r}")
        for name, value, low in (("execute", execute, 1), ("delay", delay, 0), ("skip", skip, 0)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"RealtimeChunkBroker: {name} must be an int >= {low}, found {value!r}")
        self.execute, self.delay, self.mode, self.skip = int(execute), int(delay), mode, int(skip)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: no chunk, clock at 0, counters cleared."""
        self.t = 0
        self._cur: _Chunk | None = None
        self._pending: tuple[np.ndarray, Any, int] | None = None
        self._asked_at: int | None = None
        self.queries = 0
        self.switches: list[int] = []  # control steps at which a new chunk's first row was commanded
        self.hold_steps = 0  # steps with no row to command (waiting, or a chunk that ran out)

    def _query_step(self, cur: _Chunk) -> int:
        """Steps after ``cur.t_query`` at which the next query goes out."""
        if self.mode == "sync":
            return cur.start + self.execute
        return cur.start + max(self.execute - self.delay, 0)

    def poll(self) -> QueryRequest | None:
        """The query to send at this control step, or None (one query in flight at a time)."""
        self._apply_reply()
        if self._pending is not None or self._asked_at is not None:
            return None
        cur = self._cur
        if cur is None:
            return self._ask(None, None, 0)
        p = self.t - cur.t_query
        if p < self._query_step(cur):
            return None
        if self.mode == "sync":
            self._cur = None  # the robot holds while it waits
            return self._ask(None, None, 0)
        if self.mode == "naive":
            return self._ask(None, None, 0)
        rows = cur.rows[p:]
        if len(rows) == 0:
            return self._ask(None, None, 0)
        delay = max(0, min(self.delay, len(rows) - self.skip))
        return self._ask(rows, cur.frame, delay)

    def _ask(self, prev: np.ndarray | None, frame: Any, delay: int) -> QueryRequest:
        self._asked_at = self.t
        self.queries += 1
        return QueryRequest(None if prev is None else np.array(prev), frame, delay)

    def deliver(self, chunk: np.ndarray, frame: Any = None) -> None:
        """The policy's reply (H, A) to the query of this control step's ``poll``, with its frame."""
        if self._asked_at is None:
            raise ValueError("RealtimeChunkBroker.deliver: no query is in flight (poll() returned None)")
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] <= self.skip:
            raise ValueError(
                f"RealtimeChunkBroker.deliver: expected a chunk (H > {self.skip}, A), found shape {chunk.shape}"
            )
        self._pending = (chunk, frame, self._asked_at)
        self._asked_at = None

    def _apply_reply(self) -> None:
        """Switch to the pending reply once ``delay`` steps have passed since its query."""
        pend = self._pending
        if pend is None or self.t - pend[2] < self.delay:
            return
        rows, frame, t_q = pend
        if self._cur is None:  # first chunk, or sync: the robot waited, so the chunk starts now
            self._cur = _Chunk(rows, frame, self.t, 0)
        else:
            self._cur = _Chunk(rows, frame, t_q, self.t - t_q)
        self._pending = None
        self.switches.append(self.t)

    def act(self) -> tuple[np.ndarray, Any] | None:
        """The row to command at this control step and its chunk's frame, or None (hold); advances the clock."""
        if self._asked_at is not None:
            raise ValueError("RealtimeChunkBroker.act: a query was polled but its reply not delivered")
        self._apply_reply()
        cur = self._cur
        self.t += 1
        if cur is None:
            self.hold_steps += 1
            return None
        r = self.t - 1 - cur.t_query + self.skip
        if r >= len(cur.rows):
            self.hold_steps += 1
            return None
        return cur.rows[r], cur.frame
