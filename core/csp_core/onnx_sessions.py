"""The one place that opens onnxruntime sessions for bundles.

onnxruntime's global thread pool is process-wide for real: once created, every later
session in the process must opt out of per-session threads or onnxruntime refuses it. And
on a small CPU the pool matters: two sessions with private spinning pools were measured
about 2x slower on 2 cores than the same sessions sharing one. So the server's engine, the
bundle runtime (:class:`csp_core.runtime.BundleRuntime`) and the tests all open
sessions here, and the policy is simple:

* ``shared_pool=True`` (the default): create the process-wide pools once (sized by the
  first caller; later sizes are ignored with a log line) and share them;
* ``shared_pool=False``: private per-session threads, for a library user who wants them;
  if some other code in the process already created the global pools, onnxruntime would
  refuse, so the session joins them instead of failing.

Importing this module imports onnxruntime; nothing in :mod:`csp_core`'s light modules
imports it.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from typing import Any

import onnxruntime as ort

__all__ = ["open_session", "shared_pool_sizes"]

log = logging.getLogger("csp_core.onnx_sessions")

_LOCK = threading.Lock()
_pool: tuple[int, int] | None = None


def _ensure_pool(intra: int, inter: int) -> None:
    global _pool
    with _LOCK:
        if _pool is None:
            try:
                ort.set_global_thread_pool_sizes(intra, inter)
            except Exception as exc:  # created by code outside this module: share it
                log.info("joining onnxruntime's existing global thread pools (%s)", exc)
            _pool = (intra, inter)
        elif _pool != (intra, inter):
            log.info("onnxruntime global thread pools already sized %s; keeping them", _pool)


def shared_pool_sizes() -> tuple[int, int] | None:
    """(intra, inter) sizes of the process-wide pools, or None before the first shared session."""
    return _pool


def open_session(
    path: str | os.PathLike[str],
    *,
    providers: Sequence[str] = ("CPUExecutionProvider",),
    intra_op_threads: int = 0,
    inter_op_threads: int = 1,
    shared_pool: bool = True,
) -> Any:
    """An ``onnxruntime.InferenceSession`` for ``path`` under the policy above.

    ``intra_op_threads=0`` lets onnxruntime pick (one per core). Graph optimizations are all
    on; onnxruntime's own log is limited to errors.
    """
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if shared_pool:
        _ensure_pool(intra_op_threads, inter_op_threads)
        so.use_per_session_threads = False
    else:
        so.intra_op_num_threads = intra_op_threads
        so.inter_op_num_threads = inter_op_threads
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=list(providers))
    except Exception as exc:
        if shared_pool or "global thread pool" not in str(exc):
            raise
        so.use_per_session_threads = False
        return ort.InferenceSession(str(path), sess_options=so, providers=list(providers))
