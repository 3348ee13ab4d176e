"""What crosses between the control loop and the link to the server, in the client's terms.

The policy contract (:class:`PolicySpec`, :class:`ObservationField`, :class:`Stage`) is
:mod:`csp_core.contract`'s, re-exported here for the client's modules; this module adds
what only the client has: the request it sends and the replies it receives.

* :class:`Ticket`: the client's record of one request: its id, the tick of its
  observation and when the loop handed it over. Made once by the mailbox; the scheduler
  (for retries and coverage) and every reply to it (for latency) refer to the same object,
  so the send time exists in exactly one place.
* :class:`Request`: a ticket plus the observation, on its way through a link.
* :class:`Chunk` / :class:`ReplyError`: what came back.

No protobuf here: links translate their payloads into these, so the scheduler, the control
loop and the recorder never depend on the wire or on any one link. Times are on the
client's monotonic clock (``time.monotonic``), the only clock the client trusts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from csp_core.contract import ObservationField, PolicySpec, Stage

__all__ = ["Chunk", "ObservationField", "PolicySpec", "Reply", "ReplyError", "Request", "Stage", "Ticket"]


@dataclass(frozen=True)
class Ticket:
    """One request as the client remembers it (see module doc)."""

    request_id: int
    tick: int
    #: Client monotonic time at which the loop handed the observation over; latency is
    #: measured from here, so queueing, encoding and injected delays all count.
    sent_at: float


@dataclass(frozen=True)
class Request:
    """An observation taken at ``ticket.tick``, on its way to the server.

    ``images``: the camera frames already encoded for the wire (``{key: csp.v1.Image}``, sent
    as they are), or a function returning them that the link calls on the sender thread
    (encoding off the control thread), or None (image keys in ``obs`` are raw frames, which
    the link encodes). ``obs`` keeps the raw frames either way.
    """

    ticket: Ticket
    obs: Mapping[str, np.ndarray]
    instruction: str = ""
    coarse_first: bool = False
    images: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None

    @property
    def request_id(self) -> int:
        return self.ticket.request_id

    @property
    def tick(self) -> int:
        return self.ticket.tick


@dataclass
class Chunk:
    """K actions starting at control tick ``start_tick``, as received by the client.

    ``actions`` may be a read-only view of the received message (nothing downstream writes
    to it). The mailbox stamps ``received_at`` and ``ticket`` on arrival; ``latency_s`` is
    NaN when the request is unknown (forgotten, or from before a restart).
    """

    start_tick: int
    actions: np.ndarray
    stage: Stage = Stage.FINAL
    request_id: int = 0
    server_total_ms: float = math.nan
    model_version: str = ""
    ticket: Ticket | None = None
    received_at: float = math.nan

    @property
    def sent_at(self) -> float:
        return math.nan if self.ticket is None else self.ticket.sent_at

    @property
    def latency_s(self) -> float:
        return self.received_at - self.sent_at

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class ReplyError:
    """The answer that one observation failed (the stream goes on)."""

    code: str
    message: str
    request_id: int = 0
    field: str = ""
    received_at: float = math.nan
    #: False when the link could not authenticate it (a Zenoh query error with a token set):
    #: it is reported, but it does not complete its request in the mailbox.
    trusted: bool = True

    @staticmethod
    def not_sent(request: Request, exc: Exception) -> ReplyError:
        """The client's own answer for a request its link could not encode."""
        field = str(getattr(exc, "field", ""))
        return ReplyError("INVALID_ARGUMENT", f"not sent: {exc}", request.request_id, field)


Reply = Chunk | ReplyError
