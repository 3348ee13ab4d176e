"""The server serves what csp-export really writes (torch-exported graphs), not only fixtures.

Skipped without torch: the server itself never needs it, only this test's bundle does.
"""

import grpc
import numpy as np
import pytest
from support import ServerThread, sample_inputs

from csp_core.bundle import load_language_table, read_manifest
from csp_core.onnx_sessions import open_session
from csp_protos.codec import decode_chunk, make_observation, pb
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.config import ServerConfig

pytest.importorskip("torch", reason="exporting a real bundle needs the train extra")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from csp_training.export import export_bundle
    from csp_training.synthetic import record_synthetic
    from csp_training.trainer import TrainRequest, train

    d = tmp_path_factory.mktemp("real")
    data = record_synthetic(d / "a.hdf5", episodes=3, seed=0, cameras=("agentview",), image_size=32)
    keys = ["robot0_eef_pos", "robot0_gripper_qpos", "object", "agentview_image"]
    req = TrainRequest(
        [str(data)], "csp", 8, d / "run", split=3, config="tiny", steps=5, obs_keys=keys, show_progress=False
    )
    export_bundle(train(req).checkpoint, d / "bundle")
    return d / "bundle"


def test_exported_bundle_served_coarse_first_and_matches_the_fused_graph(bundle):
    m = read_manifest(bundle)
    assert {"low", "high", "fused"} <= set(m.graphs)
    state, images = sample_inputs(m)
    # global_threadpool=False: never create process-wide pools in pytest
    cfg = ServerConfig.of(bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="off", no_zenoh=True,
                          warmup_iters=1, global_threadpool=False)  # fmt: skip
    with (
        ServerThread(cfg) as srv,
        grpc.insecure_channel(srv.endpoints["grpc"].removeprefix("grpc://")) as ch,
    ):
        stub = pb_grpc.PolicyServiceStub(ch)
        spec = stub.GetSpec(pb.GetSpecRequest(), timeout=5)
        assert spec.chunk == m.chunk and spec.coarse_available
        msg = make_observation(
            state, images, instruction=m.instructions[0], coarse_first=True, image_encoding="png"
        )
        replies = list(stub.StreamInfer(iter([msg]), timeout=10))
        assert [pb.Stage.Name(r.chunk.stage) for r in replies] == ["COARSE", "FINAL"]
        final = decode_chunk(replies[-1].chunk).actions
        unary = decode_chunk(stub.Infer(msg, timeout=10)).actions
    feeds = {f"obs.{k}": v[None] for k, v in {**state, **images}.items()}
    feeds["lang"] = load_language_table(bundle, m)[:1]
    fused = open_session(bundle / m.graphs["fused"])
    fused = fused.run(["actions"], feeds)[0][0]
    np.testing.assert_allclose(final, fused, atol=1e-4)  # staged path + ChunkDecoder
    np.testing.assert_allclose(unary, fused, atol=1e-5)  # fused path
