"""Generated code for proto package ``csp.v1`` (see ``protos/csp/v1/policy.proto``).

The modules next to this file are written by the build. When they are missing (a fresh
clone that has not been installed yet), importing them fails with a message saying how to
generate them instead of a bare ``ModuleNotFoundError``.
"""

from __future__ import annotations

from pathlib import Path

_GENERATED = ("policy_pb2", "policy_pb2_grpc")
_HOW = (
    "the generated protobuf modules are missing: run `pip install -e .` (the build generates "
    "them) or `python protos/csp_protos/_generate.py` (needs grpcio-tools)"
)


def __getattr__(name: str) -> object:
    # ``from csp_protos.v1 import policy_pb2`` asks for the attribute before importing the
    # submodule: let the import go ahead when the file is there, explain when it is not.
    if name in _GENERATED and not (Path(__file__).parent / f"{name}.py").exists():
        raise ImportError(f"csp_protos.v1.{name}: {_HOW}")
    raise AttributeError(name)
