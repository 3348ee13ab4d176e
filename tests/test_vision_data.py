"""Camera data for training: observation sets, bad camera data, the loader and augmentation."""

import h5py
import numpy as np
import pytest
import torch

from csp_core.contract import ObservationField
from csp_core.dataset import IMAGE_FILTERS, DatasetError, DatasetFile, DatasetWriter
from csp_training.config import load_config
from csp_training.data import (
    OBS_PRESETS,
    StepBatches,
    build_samples,
    load_demos,
    obs_preset,
    random_shift,
    step_loader,
)
from csp_training.synthetic import record_synthetic
from csp_training.trainer import TrainRequest, _Batches, prepare

PROPRIO = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


def write_camera_demos(d):
    """Synthetic demos with two 16 px cameras under the sim's key names."""
    src = record_synthetic(d / "src.hdf5", episodes=5, seed=0, cameras=("agentview",), image_size=16)
    out = d / "cams.hdf5"
    with DatasetFile(src) as f, DatasetWriter(out, env_args=f.env_args, problem_info=f.problem_info) as w:
        for name in f.demo_names:
            demo = f.load(name)
            obs = dict(demo.obs)
            obs["robot0_eye_in_hand_image"] = obs["agentview_image"][:, ::-1].copy()
            w.add(actions=demo.actions, states=demo.states, obs=obs)
        w.commit()
    return out


@pytest.fixture(scope="module")
def cams(tmp_path_factory):
    return write_camera_demos(tmp_path_factory.mktemp("vision"))


def test_presets_without_privileged_state():
    for name, keys in OBS_PRESETS.items():
        assert ("object" in keys) == (name == "state")
    assert obs_preset("vision") == ["agentview_image", "robot0_eye_in_hand_image", *PROPRIO]
    with pytest.raises(ValueError, match="unknown observation set 'pixels'"):
        obs_preset("pixels")


def test_vision_set_loads_cameras_as_contract_fields(cams):
    demos = load_demos([cams], obs_preset("vision"), chunk=8)
    assert all(isinstance(o, ObservationField) for o in demos.obs_keys)
    assert [o.key for o in demos.image_keys] == ["agentview_image", "robot0_eye_in_hand_image"]
    assert all(o.is_image and o.shape == (16, 16, 3) for o in demos.image_keys)
    assert [o.key for o in demos.state_keys] == PROPRIO and "object" not in [o.key for o in demos.obs_keys]


def _rewrite(src, dst, key, value_fn):
    with DatasetFile(src) as f, DatasetWriter(dst, env_args=f.env_args, problem_info=f.problem_info) as w:
        for name in f.demo_names:
            demo = f.load(name)
            obs = {k: v for k, v in demo.obs.items() if k != key}
            v = value_fn(demo.obs[key])
            if v is not None:
                obs[key] = v
            w.add(actions=demo.actions, states=demo.states, obs=obs)
        w.commit()
    return dst


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda a: None, r"cams_bad\.hdf5: demo_0 has no observation 'robot0_eye_in_hand_image'"),
        (
            lambda a: a.astype(np.float32) / 255,
            r"cams_bad\.hdf5: demo_0/obs/robot0_eye_in_hand_image is a camera but has dtype float32",
        ),
        (
            lambda a: a[..., :1].copy(),
            r"cams_bad\.hdf5: demo_0/obs/robot0_eye_in_hand_image .* shape \(\d+, 16, 16, 1\);"
            r" images must be uint8 \(T, H, W, 3\)",
        ),
        (
            lambda a: a.reshape(a.shape[0], -1).copy(),
            r"cams_bad\.hdf5: demo_0/obs/robot0_eye_in_hand_image is a camera but has dtype uint8 and shape",
        ),
    ],
    ids=["missing", "float", "one-channel", "flattened"],
)
def test_bad_camera_data_is_one_error_naming_file_and_field(cams, tmp_path, fn, match):
    bad = _rewrite(cams, tmp_path / "cams_bad.hdf5", "robot0_eye_in_hand_image", fn)
    with pytest.raises(DatasetError, match=match):
        load_demos([bad], obs_preset("vision"), chunk=8)


def test_camera_sizes_must_agree_across_demos(cams, tmp_path):
    bad = tmp_path / "sizes.hdf5"
    with DatasetFile(cams) as f, DatasetWriter(bad, env_args=f.env_args, problem_info=f.problem_info) as w:
        for i, name in enumerate(f.demo_names[:2]):
            demo = f.load(name)
            obs = dict(demo.obs)
            if i == 1:
                obs["agentview_image"] = np.zeros((len(demo), 20, 20, 3), np.uint8)
            w.add(actions=demo.actions, states=demo.states, obs=obs)
        w.commit()
    with pytest.raises(DatasetError, match=r"demo_1/obs/agentview_image has shape \(20, 20, 3\)"):
        load_demos([bad], obs_preset("vision"), chunk=8)


def test_writer_chunks_every_frame_with_the_chosen_filter(cams, tmp_path):
    for name, kw in IMAGE_FILTERS.items():
        out = tmp_path / f"{name}.hdf5"
        with DatasetWriter(out, env_args={}, problem_info={}, image_filter=name) as w:
            frames = np.ones((4, 8, 8, 3), np.uint8)
            w.add(actions=np.zeros((4, 7)), states=None, obs={"agentview_image": frames})
            w.commit()
        with h5py.File(out) as f:
            ds = f["data/demo_0/obs/agentview_image"]
            assert ds.chunks == (1, 8, 8, 3) and ds.compression == kw.get("compression")
            assert (ds[()] == 1).all()
    with pytest.raises(DatasetError, match="unknown image filter 'zstd'"):
        DatasetWriter(tmp_path / "x.hdf5", env_args={}, problem_info={}, image_filter="zstd")


def test_random_shift_keeps_size_and_content_moves_by_at_most_pad():
    rng = np.random.default_rng(0)
    img = np.zeros((64, 16, 16, 3), np.uint8)
    img[:, 8, 8] = 255  # one bright pixel per image
    out = random_shift(img, 3, rng)
    assert out.shape == img.shape and out.dtype == np.uint8
    n, ys, xs = np.nonzero(out[..., 0] == 255)
    assert n.tolist() == list(range(64))  # each image keeps its one pixel
    dy, dx = ys - 8, xs - 8
    assert set(dy.tolist()) == set(dx.tolist()) == set(range(-3, 4))  # each axis: all of [-pad, pad]
    # the two axes drawn on their own (issue 24: shifts tied to a diagonal passed this test)
    assert np.any(dy != dx) and np.any(dy != -dx) and len({(y, x) for y, x in zip(dy, dx, strict=True)}) > 20
    assert random_shift(img, 0, rng) is img


def test_random_shift_by_one_pixel_shifts_too():
    """The smallest shift, ``aug_shift: 1``, moves the images by -1, 0 or +1 on each axis (a
    shift that only starts at 2 trained a pad-1 config on unshifted frames)."""
    img = np.zeros((64, 16, 16, 3), np.uint8)
    img[:, 8, 8] = 255
    out = random_shift(img, 1, np.random.default_rng(2))
    n, ys, xs = np.nonzero(out[..., 0] == 255)
    assert n.tolist() == list(range(64))
    assert set((ys - 8).tolist()) == set((xs - 8).tolist()) == {-1, 0, 1}


def test_random_shift_repeats_the_edges_and_keeps_each_sample_its_own():
    """DrQ pads by repeating the edge pixels: a shifted plain image is the same plain image
    (never a black frame that no camera shows), and each sample of the batch is shifted from
    its own image, never from its neighbour's."""
    colours = np.arange(1, 65, dtype=np.uint8) * 3  # sample i: one colour of its own, none black
    img = np.broadcast_to(colours[:, None, None, None], (64, 16, 16, 3)).copy()
    out = random_shift(img, 4, np.random.default_rng(3))
    np.testing.assert_array_equal(out, img)


def _source(cams, shift, seed=0):
    req = TrainRequest([str(cams)], "csp", 8, "unused", split=3, config="tiny", obs_keys=obs_preset("vision"))
    cfg = load_config("tiny", {"aug_shift": shift})
    prep = prepare(req, cfg)
    order = _Batches(len(prep.train), 16, seed)
    return prep, StepBatches(prep.train, prep.train_targets, order, seed=seed, shift=shift)


def test_loader_batches_are_a_function_of_seed_and_step_in_workers_or_not(cams):
    prep, src = _source(cams, shift=2)
    inline = list(step_loader(src, range(3, 7), workers=0, prefetch=2, pin=False))
    workers = list(step_loader(src, range(3, 7), workers=2, prefetch=2, pin=False))
    for a, b in zip(inline, workers, strict=True):
        assert a["images"][0].dtype == torch.uint8 and a["images"][0].shape == (16, 16, 16, 3)
        for x, y in zip(a["images"], b["images"], strict=True):
            assert torch.equal(x, y)
        assert torch.equal(a["state"], b["state"])
        assert torch.equal(a["targets"]["coeff"], b["targets"]["coeff"])
    # augmentation is on in training: the same indices, shifted frames
    plain = StepBatches(prep.train, prep.train_targets, src.order, seed=0, shift=0)[3]
    assert torch.equal(plain["state"], inline[0]["state"])
    assert not torch.equal(plain["images"][0], inline[0]["images"][0])
    # and off without a shift: the stored frames exactly
    idx = np.asarray(src.order(3))
    assert np.array_equal(plain["images"][0].numpy(), prep.train.images["agentview_image"][idx])


def test_build_samples_keeps_one_copy_of_each_frame(cams):
    prep, _ = _source(cams, shift=0)
    assert all("agentview_image" not in ep.obs for ep in prep.demos.episodes)
    n = len(prep.train) + len(prep.val)
    again = build_samples(load_demos([cams], obs_preset("vision")), list(range(5)), 8)
    assert len(again) == n
