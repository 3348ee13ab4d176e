"""An in-process policy behind the transport interface: for tests, benchmarks and demos.

It runs the policy on the transport's sender thread, exactly where a real transport would
do network I/O, so the control loop sees the same asynchrony (replies arrive on another
thread, some time after the request). ``compute_s`` emulates model time; latency and loss
on the link come from :class:`csp_client.faults.FaultInjector` wrapped around it.
:meth:`kill` / :meth:`revive` emulate a server process dying and coming back.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np

from csp_core.spectral import truncate_high

from ..messages import Chunk, PolicySpec, ReplyError, Stage
from ..transport import BackgroundTransport, Request, TransportError

__all__ = ["InProcessTransport", "PolicyFn"]

#: ``policy(obs, tick, instruction) -> (K, A) actions`` in physical units.
PolicyFn = Callable[[Mapping[str, np.ndarray], int, str], np.ndarray]


class InProcessTransport(BackgroundTransport):
    """Serve ``policy`` from a background thread of this process.

    Args:
        policy: the policy function.
        spec: the spec it answers ``connect`` with.
        compute_s: seconds of emulated model time per FINAL chunk (COARSE takes half).
        model_version: echoed in chunks.
    """

    def __init__(
        self,
        policy: PolicyFn,
        spec: PolicySpec,
        *,
        compute_s: float = 0.0,
        model_version: str = "inprocess",
        session_id: str = "csp-client",
    ) -> None:
        super().__init__(session_id=session_id)
        self._policy = policy
        self._spec = spec
        self.compute_s = float(compute_s)
        self.model_version = model_version
        self._alive = True

    def kill(self) -> None:
        """The server dies: requests fail from now on (the link goes down)."""
        self._alive = False
        self._on_link_down()

    def revive(self) -> None:
        self._alive = True
        self._on_link_up()

    def _open(self, timeout_s: float) -> PolicySpec:
        if not self._alive:
            raise TransportError("in-process policy is not running")
        return self._spec

    def _send(self, req: Request) -> None:
        if not self._alive:
            raise TransportError("in-process policy is not running")
        spec = self._spec
        try:
            actions = np.asarray(self._policy(req.obs, req.tick, req.instruction), dtype=np.float64)
        except Exception as exc:  # a policy error is an answer about this observation, not a dead link
            self._deliver(ReplyError("INTERNAL", str(exc), request_id=req.request_id))
            return
        if actions.shape != (spec.chunk, spec.action_dim):
            self._deliver(
                ReplyError(
                    "INTERNAL",
                    f"policy returned shape {actions.shape}, spec says {(spec.chunk, spec.action_dim)}",
                    request_id=req.request_id,
                )
            )
            return
        if req.coarse_first and spec.coarse_available and 0 < spec.split < spec.chunk:
            if self.compute_s > 0:
                time.sleep(self.compute_s / 2)
            coarse = truncate_high(actions, spec.chunk - spec.split, dims=list(spec.dct_dims))
            self._deliver(self._chunk(req, coarse, Stage.COARSE))
            if self.compute_s > 0:
                time.sleep(self.compute_s / 2)
        elif self.compute_s > 0:
            time.sleep(self.compute_s)
        if not self._alive:
            raise TransportError("in-process policy died while computing")
        self._deliver(self._chunk(req, actions, Stage.FINAL))

    def _chunk(self, req: Request, actions: np.ndarray, stage: Stage) -> Chunk:
        return Chunk(
            start_tick=req.tick,
            actions=actions,
            stage=stage,
            request_id=req.request_id,
            model_version=self.model_version,
        )
