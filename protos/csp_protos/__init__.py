"""The CSP wire protocol in Python: generated messages plus the one tensor/image codec.

* ``csp_protos.v1.policy_pb2`` / ``policy_pb2_grpc``: generated from ``protos/csp/v1/
  policy.proto`` by the build (never edited, never committed); proto package ``csp.v1``.
* :mod:`csp_protos.codec`: numpy <-> ``Tensor``, image encode/decode, observation
  validation against a bundle's spec. Server and client both use it, so there is one
  definition of what a well-formed message is.

The import name is ``csp_protos`` because ``csp`` belongs to another project on PyPI.
"""
