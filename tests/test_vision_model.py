"""Camera policies: encoder shapes, uint8 graph inputs, export parity, augmentation never exported."""

import json

import numpy as np
import onnx
import pytest
import torch
from test_vision_data import write_camera_demos

from csp_core.bundle import read_manifest
from csp_core.runtime import BundleRuntime
from csp_training.checkpoint import load_policy
from csp_training.config import load_config
from csp_training.data import obs_preset
from csp_training.export import export_bundle
from csp_training.model import CNNEncoder, SpatialSoftmaxEncoder, Stage, image_encoder
from csp_training.trainer import TrainRequest, train


def test_spatial_softmax_encoder_tokens_and_keypoints():
    enc = SpatialSoftmaxEncoder([8, 16, 16], 32, keypoints=6, tokens=2)
    x = torch.randint(0, 256, (3, 24, 20, 3), dtype=torch.uint8)
    assert enc(x).shape == (3, 2, 32)
    kp = enc.keypoint_xy(x)
    assert kp.shape == (3, 6, 2) and float(kp.detach().abs().max()) <= 1.0
    # a keypoint follows a bright blob: the soft argmax tells *where*, which pooling loses
    enc = SpatialSoftmaxEncoder([4], 8, keypoints=1, tokens=1)
    with torch.no_grad():
        conv = enc.convs[0]
        conv.weight.zero_()
        conv.bias.zero_()
        conv.weight[:, :, 2, 2] = 1.0  # the centre tap: the map is the (downsampled) image
        enc.heat.weight.fill_(1.0)
        enc.heat.bias.zero_()
        enc.log_temperature.fill_(-3.0)
    xs = []
    for col in (4, 28):
        img = torch.zeros((1, 32, 32, 3), dtype=torch.uint8)
        img[0, 14:18, col : col + 4] = 255
        xs.append(float(enc.keypoint_xy(img)[0, 0, 0]))
    assert xs[0] < -0.5 < 0.5 < xs[1]


def test_gap_encoder_is_the_legacy_one_token():
    enc = image_encoder("gap", [8, 16], 32)
    assert isinstance(enc, CNNEncoder)
    assert enc(torch.zeros((2, 16, 16, 3), dtype=torch.uint8)).shape == (2, 1, 32)
    with pytest.raises(ValueError, match="one token"):
        image_encoder("gap", [8], 32, tokens=2)


def test_stage_counts_camera_tokens_against_the_block_size():
    kw = dict(
        hidden=16, layers=1, heads=2, dropout=0.0, state_dim=3, n_images=2, cnn_channels=[4],
        image_encoder_kind="spatial_softmax", keypoints=4, lang_dim=8, n_cond=0, cond_dim=0,
        row_dim=2, gripper_out=None, name="t",
    )  # fmt: skip
    stage = Stage(block_size=2 + 2 * 3 + 7, image_tokens=3, rows=8, **kw)
    assert stage.n_ctx == 2 + 2 * 3
    out, _ = stage(torch.zeros(2, 3), [torch.zeros((2, 16, 16, 3), dtype=torch.uint8)] * 2, torch.zeros(2, 8))
    assert out.shape == (2, 8, 2)
    with pytest.raises(ValueError, match="needs 15 tokens"):
        Stage(block_size=14, image_tokens=3, rows=8, **kw)


def test_vision_presets_are_consistent():
    for name in ("table_cpu_vision", "paper_vision"):
        cfg = load_config(name)
        assert cfg.image_encoder == "spatial_softmax" and cfg.aug_shift > 0 and cfg.loader_workers >= 1
    paper = load_config("paper_vision")
    # a K=64 single trunk: language, state, two cameras' tokens and 63 queries fit
    assert 1 + 1 + 2 * paper.image_tokens + 63 <= paper.block_size
    assert (paper.hidden, paper.layers, paper.heads) == (256, 8, 4)


@pytest.fixture(scope="module")
def vision_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("vruns")
    cams = write_camera_demos(d)
    out = {}
    for method in ("csp", "time_chunk"):
        req = TrainRequest(
            [str(cams)], method, 8, d / method, split=3, config="tiny", steps=6,
            obs_keys=obs_preset("vision"), language="learned", show_progress=False,
            overrides={"aug_shift": 2, "loader_workers": 1},
        )  # fmt: skip
        out[method] = (train(req), d / method)
    return out


def test_training_from_pixels_reports_throughput_and_data_wait(vision_runs):
    for res, _ in vision_runs.values():
        # the share's value is checked against a controlled clock in test_train_wait_share.py
        assert res.samples_per_s > 0 and res.data_wait_share is not None
        assert "object" not in res.obs_keys
    log = [json.loads(x) for x in (vision_runs["csp"][1] / "train_log.jsonl").read_text().splitlines()]
    assert any("data_wait_share" in r for r in log)


@pytest.mark.parametrize("method", ["csp", "time_chunk"])
def test_export_takes_uint8_frames_at_the_trained_size_and_matches_torch(vision_runs, tmp_path, method):
    _, ck = vision_runs[method]
    res = export_bundle(ck, tmp_path / "b")
    assert res.parity_max_abs_err <= 1e-4
    m = read_manifest(tmp_path / "b")
    assert m.extra["images"] == {
        k: {"height": 16, "width": 16, "channels": 3, "layout": "HWC", "dtype": "uint8"}
        for k in ("agentview_image", "robot0_eye_in_hand_image")
    }
    assert m.extra["image_normalization"] == "in_graph"
    g = onnx.load(str(tmp_path / "b" / "policy.onnx")).graph
    ins = {i.name: i.type.tensor_type for i in g.input}
    for k in ("agentview_image", "robot0_eye_in_hand_image"):
        t = ins[f"obs.{k}"]
        assert t.elem_type == onnx.TensorProto.UINT8
        assert [d.dim_value for d in t.shape.dim][1:] == [16, 16, 3]
    # augmentation is off in the graph: frames in, the same actions out, equal to eager eval
    policy, _ = load_policy(ck)
    policy.eval()
    rt = BundleRuntime(tmp_path / "b", graph="fused")
    rng = np.random.default_rng(0)
    obs = {
        o.key: rng.integers(0, 256, (2, *o.shape), dtype=np.uint8)
        if o.is_image
        else rng.normal(size=(2, *o.shape)).astype(np.float32)
        for o in m.observation
    }
    a1, a2 = rt(obs, None), rt(obs, None)
    assert np.array_equal(a1, a2)
    state = torch.from_numpy(np.concatenate([obs[o.key] for o in policy.meta.state_keys], axis=1))
    images = [torch.from_numpy(obs[o.key]) for o in policy.meta.image_keys]
    with torch.no_grad():
        ref = policy.to_actions(policy(state, images, policy.language(torch.zeros(2, dtype=torch.long))))
    assert np.max(np.abs(a1 - ref.numpy())) <= 1e-4


def test_resume_from_pixels_continues_exactly(tmp_path):
    cams = write_camera_demos(tmp_path)

    def req(out, **kw):
        return TrainRequest(
            [str(cams)], "time_chunk", 8, tmp_path / out, config="tiny", steps=6,
            obs_keys=obs_preset("vision"), language="learned", show_progress=False,
            overrides={"aug_shift": 2, "loader_workers": 1, "checkpoint_every": 3}, **kw,
        )  # fmt: skip

    train(req("straight"))
    train(req("resumed", stop_after=3))
    train(req("resumed", resume=True))
    a, _ = load_policy(tmp_path / "straight")
    b, _ = load_policy(tmp_path / "resumed")
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), k


@pytest.mark.parametrize("k", [16, 64])
def test_paper_vision_config_builds_at_the_paper_chunks(k):
    from csp_core.contract import ObservationField
    from csp_training.normalization import compute_normalization
    from csp_training.policy import Policy, PolicyMeta

    cfg = load_config("paper_vision")
    fields = [
        ObservationField(c, (128, 128, 3), "uint8") for c in ("agentview_image", "robot0_eye_in_hand_image")
    ]
    fields += [ObservationField("robot0_eef_pos", (3,)), ObservationField("robot0_gripper_qpos", (2,))]
    rng = np.random.default_rng(0)
    norm = compute_normalization(rng.normal(size=(50, 5)), rng.normal(size=(50, k, 7)), list(range(6)))
    meta = PolicyMeta("csp", k, k // 4, 7, list(range(6)), fields, ["go"], "learned", 64, True)
    policy = Policy(meta, cfg, norm).eval()
    x = [torch.zeros((1, 128, 128, 3), dtype=torch.uint8)] * 2
    with torch.no_grad():
        out = policy(torch.zeros(1, 5), x, policy.language(torch.zeros(1, dtype=torch.long)))
    assert policy.to_actions(out).shape == (1, k, 7)
