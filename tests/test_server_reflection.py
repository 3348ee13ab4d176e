"""gRPC server reflection: grpcurl-style clients list and describe the services without the .proto."""

from __future__ import annotations

import grpc
import pytest
from support import FixtureConfig, ServerThread, build_bundle

from csp_server.config import ServerConfig

reflection_pb2 = pytest.importorskip("grpc_reflection.v1alpha.reflection_pb2")
reflection_pb2_grpc = pytest.importorskip("grpc_reflection.v1alpha.reflection_pb2_grpc")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(hidden=16))
    token = tmp_path_factory.mktemp("tok") / "token"
    token.write_text("s3cret")
    cfg = ServerConfig.of(
        bundle=str(d), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True, token_file=str(token),
        warmup_iters=1, global_threadpool=False,
    )  # fmt: skip
    with ServerThread(cfg) as srv:
        yield srv


def ask(server, request):
    with grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://")) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        (reply,) = list(stub.ServerReflectionInfo(iter([request]), timeout=5))
    return reply


def test_reflection_lists_the_services_without_a_token(server):
    reply = ask(server, reflection_pb2.ServerReflectionRequest(list_services=""))
    names = {s.name for s in reply.list_services_response.service}
    assert {
        "csp.v1.PolicyService",
        "grpc.health.v1.Health",
        "grpc.reflection.v1alpha.ServerReflection",
    } <= names


def test_reflection_describes_the_policy_service(server):
    reply = ask(server, reflection_pb2.ServerReflectionRequest(file_containing_symbol="csp.v1.PolicyService"))
    files = [
        descriptor_pb2.FileDescriptorProto.FromString(b)
        for b in reply.file_descriptor_response.file_descriptor_proto
    ]
    services = {f"{f.package}.{s.name}": [m.name for m in s.method] for f in files for s in f.service}
    assert set(services["csp.v1.PolicyService"]) == {"GetSpec", "Infer", "StreamInfer"}
    messages = {m.name for f in files for m in f.message_type}
    assert {"Observation", "ActionChunk", "PolicySpec"} <= messages


def test_reflection_opens_nothing_behind_the_token(server):
    from csp_protos.codec import pb
    from csp_protos.v1 import policy_pb2_grpc as pb_grpc

    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    with channel as ch, pytest.raises(grpc.RpcError) as err:
        pb_grpc.PolicyServiceStub(ch).GetSpec(pb.GetSpecRequest(), timeout=5)
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    reply = ask(server, reflection_pb2.ServerReflectionRequest(file_containing_symbol="no.such.Service"))
    assert reply.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]
