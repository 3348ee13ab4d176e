"""Property-based attacks on every transport's validation: whatever arrives, the server answers
with a chunk or a named refusal (never INTERNAL/UNKNOWN), and keeps serving.

Fixed seed (derandomize) and bounded example counts, so this is a normal, repeatable test.
"""

import math
import time

import grpc
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import FixtureConfig, ServerThread, build_bundle, free_port, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import make_observation, pb
from csp_server.config import ServerConfig
from csp_server.errors import ServeError

FUZZ = settings(
    derandomize=True,
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
REFUSALS = {"INVALID_ARGUMENT", "OUT_OF_RANGE", "UNAUTHENTICATED"}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    build_bundle(d, FixtureConfig(images={"cam": (32, 32)}, hidden=16))
    return d


@pytest.fixture(scope="module")
def server(bundle):
    cfg = ServerConfig.of(
        bundle=str(bundle),
        grpc="127.0.0.1:0",
        http="off",
        openpi="127.0.0.1:0",
        zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
        warmup_iters=1,
        global_threadpool=False,
    )
    with ServerThread(cfg) as srv:
        yield srv


KEYS = st.sampled_from(["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "cam", "x" * 300, ""])
DTYPES = st.sampled_from([pb.FLOAT32] * 4 + [v for k, v in pb.DType.items()] + [99])
#: Hostile shapes the attacks used (overflowing products, zero-size with huge dims, too many
#: dims) mixed with arbitrary short ones.
SHAPES = st.one_of(
    st.sampled_from([[0, 2**62, 2**62], [2**31, 2**31], [1] * 70, [3], [2**63 - 1], [0]]),
    st.lists(st.sampled_from([0, 1, 2, 3, 4, 32, 2**31, 2**62]), max_size=10),
)


@st.composite
def observations(draw, bundle_state):
    """Mostly-valid observations with one or more parts broken in a hostile way."""
    state, images = bundle_state
    msg = make_observation(state, images, instruction="press the C key", image_encoding="png")
    for _ in range(draw(st.integers(0, 3))):
        part = draw(st.sampled_from(["tensor", "drop", "image", "text", "session", "tick"]))
        if part == "tensor":
            t = msg.state[draw(KEYS)]
            t.dtype = draw(DTYPES)
            del t.shape[:]
            t.shape.extend(draw(SHAPES))
            t.data = draw(st.just(b"") | st.binary(max_size=64))
        elif part == "drop" and msg.state:
            del msg.state[sorted(msg.state)[0]]
        elif part == "image":
            img = msg.images[draw(KEYS)]
            img.encoding = draw(st.sampled_from([0, 1, 2, 3, 7]))
            img.data = draw(st.one_of(st.binary(max_size=64), st.just(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)))
            img.height, img.width, img.channels = draw(st.tuples(*[st.integers(0, 5000)] * 3))
        elif part == "text":
            msg.instruction = draw(st.text(max_size=40) | st.just("y" * 5000))
        elif part == "session":
            msg.session_id = draw(st.text(max_size=20) | st.just("s" * 1000))
        else:
            msg.tick = draw(st.integers(-(2**63), 2**63 - 1))
    return msg


def test_codec_and_service_validation_only_ever_refuse_by_name(server, bundle):
    service = server.app.service
    inputs = sample_inputs(read_manifest(bundle))

    @FUZZ
    @given(observations(inputs))
    def check(msg):
        try:
            req = service.prepare(msg, "fuzz", "fuzz-session")
        except ServeError as exc:
            assert exc.code in REFUSALS, (exc.code, str(exc))
            assert exc.field and len(str(exc)) < 700
            return
        for key, value in req.obs.items():  # accepted: exactly the policy's shapes, finite
            spec = next(f for f in read_manifest(bundle).observation if f.key == key)
            assert value.shape == spec.shape and (value.dtype.kind == "u" or np.isfinite(value).all())

    check()
    assert len(service.engine.sessions) <= service.engine.config.max_sessions


def test_grpc_answers_hostile_bytes_with_named_refusals(server, bundle):
    address = server.endpoints["grpc"].removeprefix("grpc://")
    inputs = sample_inputs(read_manifest(bundle))
    with grpc.insecure_channel(address) as channel:
        infer = channel.unary_unary(
            "/csp.v1.PolicyService/Infer", response_deserializer=pb.ActionChunk.FromString
        )

        @FUZZ
        @given(st.one_of(observations(inputs).map(lambda m: m.SerializeToString()), st.binary(max_size=200)))
        def check(data):
            try:
                chunk = infer(data, timeout=10)
            except grpc.RpcError as exc:
                assert exc.code().name in REFUSALS, (exc.code(), exc.details())
                return
            actions = np.frombuffer(chunk.actions.data, np.float32)
            assert actions.size == 16 * 7 and np.isfinite(actions).all()

        check()
        ok = infer(make_observation(inputs[0], inputs[1], instruction="press the C key").SerializeToString())
        assert ok.stage == pb.FINAL  # still serving


def test_openpi_answers_hostile_frames_with_error_frames(server, bundle):
    import websockets.sync.client

    from csp_server.openpi_transport import pack, unpack

    state, images = sample_inputs(read_manifest(bundle))
    values = st.recursive(
        st.none()
        | st.booleans()
        # msgpack's integer range: a wider one fails in the test's own packb, not in the server
        | st.integers(-(2**63), 2**64 - 1)
        | st.floats()
        | st.text(max_size=10)
        | st.binary(max_size=10),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
        max_leaves=12,
    )
    frames = st.one_of(
        st.dictionaries(st.one_of(st.text(max_size=20), st.binary(max_size=8)), values, max_size=6).map(
            lambda d: msgpack.packb(d, use_bin_type=True)
        ),
        st.binary(max_size=100),
        st.builds(
            lambda extra: pack({**state, **images, "prompt": "press the C key", **extra}),
            st.dictionaries(st.sampled_from(list(state)), values, max_size=2),
        ),
    )
    with websockets.sync.client.connect(server.endpoints["openpi"], compression=None, open_timeout=10) as ws:
        unpack(ws.recv())

        @FUZZ
        @given(frames)
        def check(frame):
            ws.send(frame)
            reply = ws.recv(timeout=10)
            if isinstance(reply, str):
                code = reply.split(":")[1].strip()
                assert code in REFUSALS, reply[:300]
                assert len(reply) < 700
            else:
                assert unpack(reply)["actions"].shape == (16, 7)

        check()
        ws.send(pack({**state, **images, "prompt": "press the C key"}))
        assert unpack(ws.recv(timeout=10))["actions"].shape == (16, 7)


def test_zenoh_answers_hostile_payloads_with_named_errors(server, bundle):
    import zenoh

    from csp_protos.zenoh_config import build_config

    endpoint = server.cfg.zenoh.listen[0]
    inputs = sample_inputs(read_manifest(bundle))
    session = zenoh.open(build_config(connect=[endpoint]))
    try:
        deadline = time.monotonic() + 10
        while not list(session.get("csp/spec", timeout=1.0)) and time.monotonic() < deadline:
            time.sleep(0.1)  # peers link lazily

        @settings(derandomize=True, max_examples=25, deadline=None)
        @given(st.one_of(observations(inputs).map(lambda m: m.SerializeToString()), st.binary(max_size=100)))
        def check(payload):
            replies = list(session.get("csp/infer", payload=payload, timeout=5.0))
            assert replies, "no reply"
            for reply in replies:
                if reply.ok is not None:
                    assert (
                        math.prod(pb.ActionChunk.FromString(reply.ok.payload.to_bytes()).actions.shape) == 112
                    )
                else:
                    err = pb.Error.FromString(reply.err.payload.to_bytes())
                    assert err.code in REFUSALS | {"UNAVAILABLE"}, (err.code, err.message)

        check()
    finally:
        session.close()
    assert 'code="INTERNAL"' not in server.app.metrics.render().decode()
