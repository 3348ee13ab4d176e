"""gRPC transport: spec, unary and streaming inference, health, refusals, deadlines, auth, TLS."""

import shutil
import subprocess
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import decode_chunk, encode_image, make_observation, pb, to_tensor
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"cam": (24, 24)}, hidden=32))
    return d


def config(bundle, **kw):
    base = dict(
        bundle=str(bundle),
        grpc="127.0.0.1:0",
        http="off",
        openpi="off",
        no_zenoh=True,
        warmup_iters=1,
        grace_s=5,
    )
    return ServerConfig.of(**{**base, "global_threadpool": False, **kw})


@pytest.fixture(scope="module")
def server(bundle):
    with ServerThread(config(bundle)) as srv:
        yield srv


@pytest.fixture(scope="module")
def stub(server):
    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    yield pb_grpc.PolicyServiceStub(channel)
    channel.close()


def obs_msg(bundle, **kw):
    state, images = sample_inputs(read_manifest(bundle))
    return make_observation(state, images, instruction="press the C key", image_encoding="png", **kw)


def test_spec_describes_the_bundle(stub, bundle):
    spec = stub.GetSpec(pb.GetSpecRequest(), timeout=5)
    m = read_manifest(bundle)
    assert (spec.chunk, spec.split, spec.action_dim, spec.model_version) == (16, 4, 7, m.model_version)
    assert list(spec.instructions) == m.instructions and spec.coarse_available
    assert {f.key: list(f.shape) for f in spec.observation} == {o.key: list(o.shape) for o in m.observation}
    assert [f.is_image for f in spec.observation] == [o.is_image for o in m.observation]


def test_infer_returns_the_final_chunk(stub, bundle):
    msg = obs_msg(bundle, session_id="robot-a", tick=42, request_id=9, return_coefficients=True)
    chunk = decode_chunk(stub.Infer(msg, timeout=5))
    assert chunk.stage.name == "FINAL" and chunk.start_tick == 42 and chunk.request_id == 9
    assert chunk.actions.shape == (16, 7) and np.isfinite(chunk.actions).all()
    assert chunk.coeff_low.shape == (4, 6) and chunk.coeff_high.shape == (12, 6)
    assert chunk.session_id == "robot-a" and chunk.timings.batch_size >= 1
    # same observation, same answer; the session remembers its instruction
    msg.instruction = ""
    again = decode_chunk(stub.Infer(msg, timeout=5))
    np.testing.assert_allclose(again.actions, chunk.actions, atol=1e-6)


def test_stream_sends_coarse_then_final_and_survives_a_bad_observation(stub, bundle):
    good = obs_msg(bundle, session_id="robot-s", coarse_first=True, request_id=1)
    bad = obs_msg(bundle, session_id="robot-s", request_id=2)
    bad.state["robot0_eef_pos"].data = b"\0" * 5
    plain = obs_msg(bundle, session_id="robot-s", request_id=3)
    replies = list(stub.StreamInfer(iter([good, bad, plain]), timeout=10))
    by_id = {}
    for r in replies:
        body = r.chunk if r.WhichOneof("body") == "chunk" else r.error
        by_id.setdefault(body.request_id, []).append(r)
    stages = [pb.Stage.Name(r.chunk.stage) for r in by_id[1]]
    assert stages == ["COARSE", "FINAL"]
    assert by_id[1][0].chunk.timings.total_ms <= by_id[1][1].chunk.timings.total_ms
    (err,) = by_id[2]
    assert err.error.code == "INVALID_ARGUMENT" and err.error.field == "state.robot0_eef_pos"
    assert [pb.Stage.Name(r.chunk.stage) for r in by_id[3]] == ["FINAL"]


def invalid_cases(bundle):
    m = read_manifest(bundle)
    cam = next(o.key for o in m.observation if o.is_image)
    cases = {
        "state.robot0_eef_pos": lambda o: to_tensor(np.ones(3), o.state["robot0_eef_pos"]),  # float64
        "state.robot0_eef_quat": lambda o: to_tensor(np.ones(5, np.float32), o.state["robot0_eef_quat"]),
        "state.robot0_gripper_qpos": lambda o: to_tensor(
            np.array([np.inf, 0], np.float32), o.state["robot0_gripper_qpos"]
        ),
        "state.nope": lambda o: to_tensor(np.ones(1, np.float32), o.state["nope"]),
        f"images.{cam}": lambda o: o.images[cam].CopyFrom(encode_image(np.zeros((8, 8, 3), np.uint8), "png")),
        "instruction": lambda o: setattr(o, "instruction", "make coffee"),
        "tick": lambda o: setattr(o, "tick", -1),
    }
    cases["images.missing"] = lambda o: o.images.pop(cam)
    return cases, cam


def test_every_malformed_input_is_invalid_argument_naming_the_field(stub, bundle):
    cases, cam = invalid_cases(bundle)
    for field, mutate in cases.items():
        msg = obs_msg(bundle)
        mutate(msg)
        with pytest.raises(grpc.RpcError) as info:
            stub.Infer(msg, timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, field
        expected = f"images.{cam}" if field == "images.missing" else field
        assert expected in info.value.details(), (field, info.value.details())
    undecodable = obs_msg(bundle)
    undecodable.images[cam].CopyFrom(pb.Image(encoding=pb.Image.JPEG, data=b"\xff\xd8\xff\xe0junk"))
    with pytest.raises(grpc.RpcError, match="not a decodable JPEG"):
        stub.Infer(undecodable, timeout=5)
    assert stub.Infer(obs_msg(bundle), timeout=5).stage == pb.FINAL  # still serving everyone


def test_health_service(server):
    with grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://")) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for name in ("", "csp.v1.PolicyService"):
            resp = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert resp.status == health_pb2.HealthCheckResponse.SERVING


def test_work_past_its_deadline_is_dropped(server, stub, bundle):
    engine = server.app.engine
    original = engine._run_batch
    gate = threading.Event()

    def slow(batch):
        gate.wait(5)
        original(batch)

    engine._run_batch = slow
    try:
        blocker = stub.Infer.future(obs_msg(bundle, session_id="blocker"), timeout=10)
        time.sleep(0.05)  # the batcher is now busy with the blocker
        with pytest.raises(grpc.RpcError) as info:
            stub.Infer(obs_msg(bundle, session_id="late"), timeout=0.2)
        assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        budget = obs_msg(bundle, session_id="late", timeout_ms=50, request_id=5)
        stream = stub.StreamInfer(iter([budget]), timeout=10)
        time.sleep(0.3)
        gate.set()
        (reply,) = list(stream)
        assert reply.error.code == "DEADLINE_EXCEEDED" and reply.error.request_id == 5
        assert blocker.result().stage == pb.FINAL
    finally:
        engine._run_batch = original
        gate.set()
    text = server.app.metrics.render().decode()
    dropped = sum(
        float(line.split()[-1]) for line in text.splitlines() if line.startswith("csp_dropped_total{")
    )
    assert dropped >= 2  # neither late request reached the model


def test_token_is_required_on_every_call(bundle, tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    with (
        ServerThread(config(bundle, token_file=str(token))) as srv,
        grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch,
    ):
        stub = pb_grpc.PolicyServiceStub(ch)
        for metadata in (None, [("authorization", "Bearer wrong")], [("authorization", "s3cret")]):
            with pytest.raises(grpc.RpcError) as info:
                stub.GetSpec(pb.GetSpecRequest(), timeout=5, metadata=metadata)
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as info:
            list(stub.StreamInfer(iter([obs_msg(bundle)]), timeout=5))
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        ok = [("authorization", "Bearer s3cret")]
        assert stub.Infer(obs_msg(bundle), timeout=5, metadata=ok).stage == pb.FINAL
        channel, infer = raw_call(srv, "Infer")
        with channel:  # the token is checked before the message is even parsed
            for metadata, code in ((None, "UNAUTHENTICATED"), (ok, "INVALID_ARGUMENT")):
                with pytest.raises(grpc.RpcError) as info:
                    infer(b"\xff\xff not protobuf", timeout=5, metadata=metadata)
                assert info.value.code().name == code


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs the openssl command to make test certificates"
)
def test_mutual_tls(bundle, tmp_path):
    d = tmp_path
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
             "-days", "1", "-subj", "/CN=test-ca", cwd=d)  # fmt: skip
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("server", "client"):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "1", "-extfile", "ext.cnf", cwd=d)  # fmt: skip
    cfg = config(
        bundle, tls_cert=str(d / "server.pem"), tls_key=str(d / "server.key"), tls_client_ca=str(d / "ca.pem")
    )
    with ServerThread(cfg) as srv:
        assert srv.endpoints["grpc_security"] == "mtls"
        target = srv.endpoints["grpc"].removeprefix("grpc://")
        ca = (d / "ca.pem").read_bytes()
        creds = grpc.ssl_channel_credentials(
            ca, (d / "client.key").read_bytes(), (d / "client.pem").read_bytes()
        )
        with grpc.secure_channel(target, creds) as ch:
            spec = pb_grpc.PolicyServiceStub(ch).GetSpec(pb.GetSpecRequest(), timeout=5)
            assert spec.chunk == 16
        with grpc.secure_channel(target, grpc.ssl_channel_credentials(ca)) as ch:  # no client certificate
            with pytest.raises(grpc.RpcError) as info:
                pb_grpc.PolicyServiceStub(ch).GetSpec(pb.GetSpecRequest(), timeout=5)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        with grpc.insecure_channel(target) as ch, pytest.raises(grpc.RpcError):  # plaintext against TLS
            pb_grpc.PolicyServiceStub(ch).GetSpec(pb.GetSpecRequest(), timeout=2)


def raw_call(server, method, kind="unary"):
    """A PolicyService method that sends raw bytes: what an attacker (or a broken client) sends."""
    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    path = f"/csp.v1.PolicyService/{method}"
    if kind == "unary":
        return channel, channel.unary_unary(path, response_deserializer=pb.ActionChunk.FromString)
    return channel, channel.stream_stream(path, response_deserializer=pb.StreamReply.FromString)


def test_undecodable_messages_are_invalid_argument_and_streams_go_on(server, bundle):
    channel, infer = raw_call(server, "Infer")
    with channel, pytest.raises(grpc.RpcError) as info:
        infer(b"\xff\xff\xff\xff garbage", timeout=5)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "payload" in info.value.details() and "not a csp.v1.Observation" in info.value.details()
    good = obs_msg(bundle, request_id=2).SerializeToString()
    channel, stream = raw_call(server, "StreamInfer", "stream")
    with channel:
        replies = list(stream(iter([b"\xff\xff\xff\xff garbage", good]), timeout=10))
    kinds = sorted(r.WhichOneof("body") for r in replies)
    assert kinds == ["chunk", "error"], replies  # the bad message did not end the stream
    err = next(r.error for r in replies if r.WhichOneof("body") == "error")
    assert err.code == "INVALID_ARGUMENT" and err.field == "payload"


def test_hostile_shapes_and_huge_values_are_refused_with_short_errors(stub, bundle):
    """Overflowing shapes, too many dims and an 8 MiB prompt: INVALID_ARGUMENT, never INTERNAL,
    and the error quotes at most a few hundred characters of the bad input."""
    cases = {
        "deep": lambda o: o.state["robot0_eef_pos"].shape.extend([1] * 70),
        "overflow": lambda o: (
            o.state["robot0_eef_pos"].ClearField("shape"),
            o.state["robot0_eef_pos"].shape.extend([0, 2**62, 2**62]),
        ),
        "prompt": lambda o: setattr(o, "instruction", "x" * (8 << 20)),
        "session": lambda o: setattr(o, "session_id", "s" * (1 << 20)),
        "key": lambda o: to_tensor(np.ones(1, np.float32), o.state["k" * 100_000]),
    }
    for name, mutate in cases.items():
        msg = obs_msg(bundle)
        mutate(msg)
        with pytest.raises(grpc.RpcError) as info:
            stub.Infer(msg, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, info.value.code())
        assert len(info.value.details()) < 700, (name, len(info.value.details()))


def test_a_non_finite_chunk_is_never_sent(server, stub, bundle):
    engine = server.app.engine
    original = engine.runtime.run_fused

    def poisoned(feeds, role="fused"):
        out = original(feeds, role)
        out.actions[:] = np.nan
        return out

    engine.runtime.run_fused = poisoned
    try:
        with pytest.raises(grpc.RpcError) as info:
            stub.Infer(obs_msg(bundle), timeout=5)
    finally:
        engine.runtime.run_fused = original
    assert info.value.code() == grpc.StatusCode.OUT_OF_RANGE and "not finite" in info.value.details()
    assert "csp_nonfinite_chunks_total 1.0" in engine.metrics.render().decode()
    assert stub.Infer(obs_msg(bundle), timeout=5).stage == pb.FINAL


def test_health_is_not_serving_while_loading_and_once_stop_begins(bundle):
    """Over the wire: NOT_SERVING (and UNAVAILABLE calls) while the model loads, SERVING when
    ready, and never SERVING again once the real stop() has begun."""
    import asyncio

    from csp_server.app import ServerApp

    not_serving = health_pb2.HealthCheckResponse.NOT_SERVING

    async def main():
        app = ServerApp(config(bundle))
        original_load = app.engine.load
        loop = asyncio.get_running_loop()
        loaded, release = asyncio.Event(), asyncio.Event()

        def slow_load():
            loop.call_soon_threadsafe(loaded.set)
            asyncio.run_coroutine_threadsafe(release.wait(), loop).result(10)
            original_load()

        app.engine.load = slow_load
        start = asyncio.create_task(app.start())
        await asyncio.wait_for(loaded.wait(), 10)
        ch = grpc.aio.insecure_channel(app.endpoints["grpc"].removeprefix("grpc://"))
        health = health_pb2_grpc.HealthStub(ch)
        for name in ("", "csp.v1.PolicyService"):
            resp = await health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert resp.status == not_serving, name
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await pb_grpc.PolicyServiceStub(ch).GetSpec(pb.GetSpecRequest(), timeout=5)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE and "not loaded yet" in info.value.details()
        release.set()
        await start
        resp = await health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        assert resp.status == health_pb2.HealthCheckResponse.SERVING

        # hold one request in flight so stop() is still draining while we look
        gate = threading.Event()
        original_run = app.engine._run_batch
        app.engine._run_batch = lambda batch: (gate.wait(10), original_run(batch))
        stub = pb_grpc.PolicyServiceStub(ch)
        inflight = asyncio.ensure_future(stub.Infer(obs_msg(bundle), timeout=20))
        await asyncio.sleep(0.2)
        stopping = asyncio.create_task(app.stop())
        await asyncio.sleep(0.2)
        assert app._stopping and not stopping.done()
        try:
            resp = await health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
            assert resp.status == not_serving
        except grpc.aio.AioRpcError as exc:  # the listener may already refuse new calls
            assert exc.code() == grpc.StatusCode.UNAVAILABLE
        for name in ("", "csp.v1.PolicyService"):  # what the health servicer holds now
            resp = await app.grpc.health.Check(health_pb2.HealthCheckRequest(service=name), None)
            assert resp.status == not_serving, name
        gate.set()
        assert (await inflight).stage == pb.FINAL  # in-flight work still finishes
        await stopping
        await ch.close()

    asyncio.run(main())


def test_max_message_mb_bounds_messages_and_tensors(bundle, stub):
    """--max-message-mb: a message over it is RESOURCE_EXHAUSTED at the gRPC layer, a tensor
    that claims more bytes than it is INVALID_ARGUMENT from the codec; the server goes on."""
    default_stub = stub
    with (
        ServerThread(config(bundle, max_message_mb=0.02)) as srv,  # 20 KiB
        grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch,
    ):
        small = pb_grpc.PolicyServiceStub(ch)
        assert small.Infer(obs_msg(bundle), timeout=5).stage == pb.FINAL
        big = obs_msg(bundle)
        big.instruction = "x" * 30_000  # over-long: more than the whole message may be
        with pytest.raises(grpc.RpcError) as info:
            small.Infer(big, timeout=5)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        claim = obs_msg(bundle)
        t = claim.state["robot0_eef_pos"]
        del t.shape[:]
        t.shape.extend([8000])  # 32 000 bytes of float32 claimed in a small message
        with pytest.raises(grpc.RpcError) as info:
            small.Infer(claim, timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert (
            "state.robot0_eef_pos" in info.value.details()
            and "exceeds the limit of 20971" in info.value.details()
        )
        assert small.Infer(obs_msg(bundle), timeout=5).stage == pb.FINAL  # still serving
    # the default (32 MiB) server: the same tensor is within the limit, refused for its bytes only
    with pytest.raises(grpc.RpcError) as info:
        default_stub.Infer(claim, timeout=5)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "needs 32000" in info.value.details()


class _StreamContext:
    """Just what StreamInfer asks of a grpc.aio context."""

    def peer(self) -> str:
        return "ipv4:127.0.0.1:1"

    def time_remaining(self) -> float | None:
        return None

    def invocation_metadata(self) -> tuple:
        return ()


def test_a_stream_that_sends_and_never_reads_is_held_back_by_its_window(server, bundle):
    """An attacker (or a stuck client) that pipelines observations and never reads the replies
    used to make the server answer everything into memory; now at most ``stream_window``
    observations are taken off the stream until their replies are handed on, and once the
    reader catches up every observation is answered, in the order sent, none lost."""
    from csp_server.grpc_transport import _Servicer

    window, sent = 4, 200
    data = obs_msg(bundle, session_id="flood").SerializeToString()
    taken = []

    async def observations():
        for i in range(sent):
            taken.append(i)
            yield data

    async def attack():
        import asyncio

        servicer = _Servicer(server.app.service, stream_window=window)
        replies = servicer.StreamInfer(observations(), _StreamContext())
        first = await replies.__anext__()  # the server is answering; now stop reading
        await asyncio.sleep(0.5)
        held = len(taken)
        rest = [r async for r in replies]
        return held, [first, *rest]

    held, replies = server.call(attack())
    # the window's observations, the one whose reply was read, and the one waiting for a slot
    assert held <= window + 2, held
    assert len(replies) == sent and len(taken) == sent
    assert all(r.WhichOneof("body") == "chunk" and r.chunk.stage == pb.FINAL for r in replies)


def test_stream_window_is_a_checked_setting(bundle):
    from csp_core.cli import UsageError

    assert config(bundle, stream_window=2).limits.stream_window == 2
    with pytest.raises(UsageError, match=r"stream.window"):
        config(bundle, stream_window=0)


def test_images_decoded_in_the_pool_give_the_same_chunk_and_the_same_errors(server, stub, bundle):
    """Every compressed image is decoded off the event loop; the pixels and a bad image's error
    (naming the field) are the same as the codec's own, called inline."""
    service = server.app.service
    msg = obs_msg(bundle, session_id="pool")
    bad = obs_msg(bundle, session_id="pool")
    bad.images["cam"].data = bad.images["cam"].data[:40]  # a truncated PNG
    pooled = server.call(service.prepare_async(msg, "grpc", "peer"))
    np.testing.assert_array_equal(pooled.obs["cam"], service.schema.decode(msg)["cam"])
    assert decode_chunk(stub.Infer(msg, timeout=5)).actions.shape == (16, 7)
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(bad, timeout=5)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert info.value.details().startswith("images.cam:")


def test_a_flood_of_calls_on_one_connection_is_held_to_its_stream_limit(bundle):
    """One connection holding hundreds of unary calls open used to queue every other robot's
    call behind them. With ``grpc_max_streams`` the server never has more than that many of
    one connection's calls in hand: the gRPC client either holds the rest back or has them
    refused as UNAVAILABLE (which one depends on whether it has seen the server's SETTINGS),
    none hangs or is answered wrongly, and a robot on its own connection is answered."""
    limit, flood = 4, 200
    with ServerThread(config(bundle, grpc_max_streams=limit)) as srv:
        service = srv.app.service
        handle, running, peak = service.handle, [0], [0]

        async def counted(call, data, wire):
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            try:
                async for reply in handle(call, data, wire):
                    yield reply
            finally:
                running[0] -= 1

        service.handle = counted  # the handlers run on the server's one event loop: no lock needed
        target = srv.endpoints["grpc"].removeprefix("grpc://")
        attacker = grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)])
        robot = grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)])
        try:
            msg = obs_msg(bundle)
            attack = pb_grpc.PolicyServiceStub(attacker)
            attack.Infer(msg, timeout=10)  # connected, the server's SETTINGS are known
            calls = [attack.Infer.future(msg, timeout=30) for _ in range(flood)]
            reply = pb_grpc.PolicyServiceStub(robot).Infer(obs_msg(bundle, session_id="robot"), timeout=10)
            chunk = decode_chunk(reply)
            assert chunk.session_id == "robot" and chunk.actions.shape == (16, 7)
            codes = {}
            for call in calls:
                try:
                    call.result()
                    code = grpc.StatusCode.OK
                except grpc.RpcError as exc:
                    code = exc.code()
                codes[code] = codes.get(code, 0) + 1
        finally:
            service.handle = handle
            attacker.close()
            robot.close()
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.UNAVAILABLE}, codes
    assert codes.get(grpc.StatusCode.OK, 0) >= limit, codes  # calls within the limit are served
    assert peak[0] <= limit + 1, peak  # the flood's calls plus the robot's one


def test_grpc_max_streams_is_a_checked_setting(bundle):
    from csp_core.cli import UsageError

    assert config(bundle, grpc_max_streams=16).limits.grpc_max_streams == 16
    with pytest.raises(UsageError, match=r"grpc.max.streams"):
        config(bundle, grpc_max_streams=0)


def _server_settings(host, port):
    """The HTTP/2 SETTINGS a server sends first, read from a raw loopback socket: {id: value}."""
    import socket
    import struct

    with socket.create_connection((host, port), timeout=5) as s:
        s.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")
        buf = b""
        for _ in range(16):  # frames until the server's first (non-ACK) SETTINGS
            while len(buf) < 9:
                buf += s.recv(4096) or b""
            length, kind, flags = int.from_bytes(buf[:3], "big"), buf[3], buf[4]
            while len(buf) < 9 + length:
                buf += s.recv(4096)
            payload, buf = buf[9 : 9 + length], buf[9 + length :]
            if kind == 0x4 and not flags & 0x1:
                return dict(struct.unpack(">HI", payload[i : i + 6]) for i in range(0, length, 6))
    raise AssertionError("no SETTINGS frame from the server")


@pytest.mark.parametrize("limit", [3, 57])
def test_grpc_max_streams_reaches_the_wire_as_max_concurrent_streams(bundle, limit):
    """Issue 24: the flood test above inferred --grpc-max-streams from a peak concurrency and
    passed with the option unwired; this reads the value the server announces (HTTP/2 SETTINGS
    id 3, MAX_CONCURRENT_STREAMS), so the configured value must reach gRPC itself."""
    with ServerThread(config(bundle, grpc_max_streams=limit)) as srv:
        host, port = srv.endpoints["grpc"].removeprefix("grpc://").rsplit(":", 1)
        assert _server_settings(host, int(port)).get(0x3) == limit
