"""CSP policy server: one ONNX inference core behind gRPC, Zenoh, HTTP and an openpi WebSocket.

Layers, each usable on its own (tests drive them in-process):

* :mod:`csp_server.engine` - onnxruntime sessions, micro-batching, coarse-first stages;
* :mod:`csp_server.service` - what every transport shares: validation, instructions,
  per-session state, auth, spec and chunk messages;
* :mod:`csp_server.grpc_transport`, :mod:`~csp_server.zenoh_transport`,
  :mod:`~csp_server.http_transport`, :mod:`~csp_server.openpi_transport` - the wires;
* :mod:`csp_server.app` - starts them all on one event loop and stops them gracefully;
* :mod:`csp_server.cli` - ``csp-server``.

Nothing here imports torch; the bundle is read with JSON, ``.npy`` (no pickle) and ONNX.
"""
