"""An in-process policy behind the link interface: for tests, benchmarks and demos.

``send`` runs the policy on the mailbox's sender thread, exactly where a real link does
network I/O, so the control loop sees the same asynchrony (replies arrive on another
thread, some time after the request). ``compute_s`` emulates model time; latency and loss
come from wrapping it in :class:`csp_client.faults.FaultyLink`. :meth:`kill` /
:meth:`revive` emulate a server process dying and coming back.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np

from csp_core.spectral import truncate_high

from ..link import LinkError, LinkEvents
from ..messages import Chunk, PolicySpec, ReplyError, Request, Stage

__all__ = ["InProcessLink", "PolicyFn"]

#: ``policy(obs, tick, instruction) -> (K, A) actions`` in physical units.
PolicyFn = Callable[[Mapping[str, np.ndarray], int, str], np.ndarray]


class InProcessLink:
    """Serve ``policy`` in this process.

    Args:
        policy: the policy function.
        spec: the spec it answers ``open`` with.
        compute_s: seconds of emulated model time per FINAL chunk (COARSE takes half).
        model_version: echoed in chunks.
    """

    def __init__(
        self, policy: PolicyFn, spec: PolicySpec, *, compute_s: float = 0.0, model_version: str = "inprocess"
    ) -> None:
        self._policy = policy
        self.spec = spec
        self.compute_s = float(compute_s)
        self.model_version = model_version
        self._alive = True
        self._events: LinkEvents | None = None

    def kill(self) -> None:
        """The server dies: the link goes down and requests fail from now on."""
        self._alive = False
        if self._events is not None:
            self._events.link_down()

    def revive(self) -> None:
        self._alive = True
        if self._events is not None:
            self._events.link_up()

    def open(self, events: LinkEvents, timeout_s: float) -> PolicySpec:
        if not self._alive:
            raise LinkError("in-process policy is not running")
        self._events = events
        return self.spec

    def close(self) -> None:
        self._events = None

    def send(self, request: Request) -> None:
        events = self._events
        if not self._alive or events is None:
            raise LinkError("in-process policy is not running")
        spec, rid = self.spec, request.request_id
        try:
            actions = np.asarray(self._policy(request.obs, request.tick, request.instruction), np.float64)
        except Exception as exc:  # a policy error is an answer about this observation, not a dead link
            events.deliver(ReplyError("INTERNAL", str(exc), request_id=rid))
            return
        if actions.shape != (spec.chunk, spec.action_dim):
            said = f"policy returned shape {actions.shape}, spec says {(spec.chunk, spec.action_dim)}"
            events.deliver(ReplyError("INTERNAL", said, rid))
            return
        if request.coarse_first and spec.coarse_available and 0 < spec.split < spec.chunk:
            self._compute(0.5)
            coarse = truncate_high(actions, spec.chunk - spec.split, dims=list(spec.dct_dims))
            events.deliver(self._chunk(request, coarse, Stage.COARSE))
            self._compute(0.5)
        else:
            self._compute(1.0)
        if not self._alive:
            raise LinkError("in-process policy died while computing")
        events.deliver(self._chunk(request, actions, Stage.FINAL))

    def _compute(self, share: float) -> None:
        if self.compute_s > 0:
            time.sleep(self.compute_s * share)

    def _chunk(self, request: Request, actions: np.ndarray, stage: Stage) -> Chunk:
        return Chunk(request.tick, actions, stage, request.request_id, model_version=self.model_version)
