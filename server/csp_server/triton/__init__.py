"""NVIDIA Triton Inference Server as the compute engine of a CSP gateway.

At fleet scale the bundle's ONNX graphs run on Triton (GPU hosts, dynamic batching,
several instances per GPU, versions, hot reload, Prometheus metrics), and ``csp-server``
becomes the robots' gateway: auth, sessions, language, coarse-first, decoding and metrics
stay in the gateway; tensor compute goes to Triton through one more
:class:`csp_core.runtime.ComputeBackend`, not a second engine.

* :mod:`csp_server.triton.repository`: a Triton model repository from a bundle
  (``csp-triton repo``): ``onnxruntime`` kind (the graphs as ``onnxruntime_onnx`` models plus
  an ensemble low -> high) or ``python`` kind (a Python-backend model that runs the graph
  with onnxruntime, for Triton builds without the ONNX Runtime backend);
* :mod:`csp_server.triton.backend`: the gateway's backend (host health, least-outstanding
  routing, one retry on another host within the deadline, a circuit breaker per host,
  per-host metrics, one model version per chunk);
* :mod:`csp_server.triton.launcher`: a local ``tritonserver`` from the ``nvidia-pytriton``
  wheel (tests, benchmarks, ``csp-triton serve``);
* :mod:`csp_server.triton.cli`: ``csp-triton``.

Importing this package imports nothing heavy; the modules need the ``triton`` extra
(``tritonclient``).
"""

#: Default prefix of the Triton model names a repository gets: ``csp_low``, ``csp_high``,
#: ``csp_fused``, ``csp_stages`` (``csp-triton repo --name``, ``triton://HOST:PORT/NAME``).
DEFAULT_NAME = "csp"

#: Graph role -> model name suffix; ``stages`` is the ensemble low -> high.
ROLES = ("low", "high", "fused", "stages")


def model_name(prefix: str, role: str) -> str:
    return f"{prefix}_{role}"
