"""openpi compatibility: the real openpi-client package drives a CSP policy unchanged."""

import numpy as np
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_server.config import ServerConfig
from csp_server.errors import ServeError
from csp_server.openpi_transport import pack, unpack

websocket_client_policy = pytest.importorskip(
    "openpi_client.websocket_client_policy",
    reason="install openpi-client: pip install --no-deps -c constraints/dev.txt openpi-client",
)
import websockets.sync.client  # noqa: E402

# openpi-client calls websockets' connect() outside a context manager; websockets 17 warns.
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect.. must be used as a context manager:DeprecationWarning"
)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"agentview_image": (32, 32)}, hidden=16))
    return d


def config(bundle, **kw):
    base = dict(bundle=str(bundle), grpc="off", http="off", openpi="127.0.0.1:0", no_zenoh=True)
    return ServerConfig.of(**{**base, "warmup_iters": 1, "global_threadpool": False, **kw})


@pytest.fixture(scope="module")
def server(bundle):
    with ServerThread(config(bundle)) as srv:
        yield srv


def request(bundle, **extra):
    state, images = sample_inputs(read_manifest(bundle))
    state64 = {k: v.astype(np.float64) for k, v in state.items()}  # what numpy clients usually send
    return {**state64, **images, "prompt": "press the G key", **extra}


def test_openpi_client_gets_metadata_then_action_chunks(server, bundle):
    host, port = server.endpoints["openpi"].removeprefix("ws://").rsplit(":", 1)
    policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
    meta = policy.get_server_metadata()
    assert meta["server"] == "csp-server" and meta["action_horizon"] == 16 and meta["action_dim"] == 7
    assert set(meta["observation_keys"]) == {o.key for o in read_manifest(bundle).observation}
    out = policy.infer(request(bundle))
    assert out["actions"].shape == (16, 7) and out["actions"].dtype == np.float32
    assert "infer_ms" in out["server_timing"]
    # a bad request is an error frame (openpi-client raises), and the same connection goes on
    bad = request(bundle)
    bad["robot0_eef_pos"] = np.zeros(5)
    with pytest.raises(RuntimeError, match=r"INVALID_ARGUMENT: obs\.robot0_eef_pos: shape \[5\], expected"):
        policy.infer(bad)
    for extra, pattern in (
        ({"prompt": "dance"}, "instruction: unknown instruction 'dance'"),
        ({"unknown_key": np.zeros(1)}, r"obs\.unknown_key: unknown key"),
        ({"agentview_image": np.zeros((32, 32, 3))}, r"obs\.agentview_image: dtype float64, expected uint8"),
        ({"robot0_eef_quat": np.full(4, np.nan)}, r"obs\.robot0_eef_quat: contains NaN"),
    ):
        with pytest.raises(RuntimeError, match=pattern):
            policy.infer(request(bundle, **extra))
    again = policy.infer(request(bundle))
    np.testing.assert_allclose(again["actions"], out["actions"], atol=1e-6)
    policy._ws.close()


def test_raw_frames_that_are_not_openpi_get_error_frames(server):
    with websockets.sync.client.connect(server.endpoints["openpi"], compression=None) as ws:
        unpack(ws.recv())  # metadata first
        ws.send("hello")
        assert ws.recv().startswith("error: INVALID_ARGUMENT: frame: expected a binary msgpack frame")
        ws.send(b"\xc1\xc1 not msgpack")
        assert "not an openpi msgpack frame" in ws.recv()
        # an object-dtype array would make numpy read raw bytes as pointers: refused
        evil = {"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}
        ws.send(pack(evil))
        assert "is not allowed" in ws.recv()


def test_ragged_lists_and_mixed_keys_are_invalid_argument_not_internal(server, bundle):
    import msgpack

    with websockets.sync.client.connect(server.endpoints["openpi"], compression=None) as ws:
        unpack(ws.recv())
        ragged = {k: v.tolist() for k, v in request(bundle).items() if k != "prompt"}
        ragged["robot0_eef_pos"] = [[1.0, 2.0], [3.0]]
        ws.send(msgpack.packb({**ragged, "prompt": "press the G key"}))
        assert ws.recv().startswith("error: INVALID_ARGUMENT: obs.robot0_eef_pos: not a rectangular array")
        mixed = {
            "robot0_eef_pos": [0.0, 0.0, 0.0],
            b"robot0_eef_quat": [0.0] * 4,
            "prompt": "press the G key",
        }
        ws.send(msgpack.packb(mixed, use_bin_type=True))
        assert ws.recv().startswith("error: INVALID_ARGUMENT: obs: keys must be strings")
        ws.send(pack(request(bundle)))  # and the connection still serves
        assert unpack(ws.recv())["actions"].shape == (16, 7)
    assert "INTERNAL" not in server.app.metrics.render().decode()


def test_strict_unpack_checks_sizes():
    good = pack({"a": np.arange(6, dtype=np.float32).reshape(2, 3)})
    assert unpack(good)["a"].shape == (2, 3)
    bad = {"a": {b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}}
    with pytest.raises(ServeError, match="do not match shape"):
        unpack(pack(bad))


def test_api_key_is_checked_at_connect(bundle, tmp_path):
    (tmp_path / "t").write_text("k3y")
    with ServerThread(config(bundle, token_file=str(tmp_path / "t"))) as srv:
        host, port = srv.endpoints["openpi"].removeprefix("ws://").rsplit(":", 1)
        with pytest.raises(Exception, match="401"):
            websocket_client_policy.WebsocketClientPolicy(host, int(port), api_key="wrong")
        policy = websocket_client_policy.WebsocketClientPolicy(host, int(port), api_key="k3y")
        assert policy.infer(request(bundle))["actions"].shape == (16, 7)
        policy._ws.close()


def test_a_chunk_with_one_non_finite_action_is_an_error_frame_never_actions(server, bundle):
    """openpi clients execute whatever ``actions`` they get, with no check of their own (issue
    24): a chunk with a single NaN must reach them as an error frame, and the next one served."""
    engine = server.app.engine
    original = engine.runtime.run_fused

    def poisoned(feeds, role="fused"):
        out = original(feeds, role)
        out.actions[:, -1, -1] = np.nan  # one element per request: the last action's last dim
        return out

    host, port = server.endpoints["openpi"].removeprefix("ws://").rsplit(":", 1)
    policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
    engine.runtime.run_fused = poisoned
    try:
        with pytest.raises(RuntimeError, match=r"error: OUT_OF_RANGE: actions: .*not finite"):
            policy.infer(request(bundle))
    finally:
        engine.runtime.run_fused = original
    assert np.isfinite(policy.infer(request(bundle))["actions"]).all()
    policy._ws.close()
