"""Training data: loading (ours and foreign files), chunking, normalisation, bad input."""

import json

import h5py
import numpy as np
import pytest

from csp_core.dataset import DatasetError, DatasetWriter
from csp_core.spectral import idct
from csp_training.data import build_samples, load_demos, split_by_episode
from csp_training.normalization import compute_normalization
from csp_training.synthetic import record_synthetic

KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]


@pytest.fixture(scope="module")
def syn7(tmp_path_factory):
    return record_synthetic(tmp_path_factory.mktemp("d") / "syn7.hdf5", episodes=6, seed=1)


def write_robomimic(path, episodes=3, steps=30, action_dim=7, seed=0):
    """A robomimic-style file written with plain h5py (not our writer): env_args only,
    no problem_info, float64 obs, an extra 'mask' group, attrs robomimic writes."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}
        )
        data.attrs["total"] = episodes * steps
        f.create_group("mask").create_dataset("train", data=np.array([b"demo_0", b"demo_1"]))
        for i in range(episodes):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = steps
            g.create_dataset("actions", data=rng.uniform(-1, 1, (steps, action_dim)))
            g.create_dataset("states", data=rng.normal(size=(steps, 32)))
            g.create_dataset("rewards", data=np.zeros(steps))
            g.create_dataset("dones", data=np.zeros(steps, dtype=np.int64))
            o = g.create_group("obs")
            o.create_dataset("robot0_eef_pos", data=rng.normal(size=(steps, 3)))
            o.create_dataset("robot0_eef_quat", data=rng.normal(size=(steps, 4)))
            o.create_dataset("robot0_gripper_qpos", data=rng.normal(size=(steps, 2)))
            o.create_dataset("object", data=rng.normal(size=(steps, 10)))
            o.create_dataset("agentview_image", data=rng.integers(0, 255, (steps, 8, 8, 3), dtype=np.uint8))
    return path


def test_foreign_robomimic_file_loads_like_ours(tmp_path, syn7):
    path = write_robomimic(tmp_path / "lift.hdf5")
    demos = load_demos([path], [*KEYS, "agentview_image"], chunk=16)
    assert [o.key for o in demos.state_keys] == KEYS and demos.image_keys[0].shape == (8, 8, 3)
    assert demos.instructions == ["Lift"]  # no problem_info: the env name tells tasks apart
    ours = load_demos([syn7], KEYS, chunk=16)
    assert ours.instructions == ["reach the red target and close the gripper"]
    s = build_samples(demos, [0, 1], 16)
    assert s.state.shape == (60, 19) and s.images["agentview_image"].shape == (60, 8, 8, 3)


def test_chunks_pad_by_repeating_the_last_raw_action(syn7):
    demos = load_demos([syn7], KEYS, chunk=16)
    ep = demos.episodes[0]
    s = build_samples(demos, [0], 16)
    last = s.chunks[len(ep) - 1]
    np.testing.assert_allclose(last, np.repeat(ep.actions[-1:], 16, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s.chunks[0], ep.actions[:16], rtol=1e-6)
    # and normalised targets decode back to exactly those raw chunks (padding is not a zero)
    norm = compute_normalization(s.state, s.chunks, list(range(6)))
    c = norm.coeff_targets(s.chunks) * norm.coeff_std + norm.coeff_mean
    np.testing.assert_allclose(idct(c)[len(ep) - 1], last[:, :6], atol=1e-5)


def test_split_is_by_episode_and_per_file(tmp_path, syn7):
    other = record_synthetic(tmp_path / "b.hdf5", episodes=4, seed=2, instruction="another task")
    demos = load_demos([syn7, other], KEYS)
    train, val = split_by_episode(demos, 0.25, seed=0)
    assert not set(train) & set(val) and sorted(train + val) == list(range(10))
    assert {demos.episodes[i].file for i in val} == {str(syn7), str(other)}
    assert demos.instructions == ["reach the red target and close the gripper", "another task"]


def test_bad_inputs_are_named(tmp_path, syn7):
    four = record_synthetic(tmp_path / "four.hdf5", episodes=2, seed=0, action_dim=4)
    with pytest.raises(DatasetError, match=r"four\.hdf5: actions have 4 dims but .*syn7\.hdf5 has 7"):
        load_demos([syn7, four], KEYS)
    with pytest.raises(DatasetError, match=r"syn7\.hdf5: demo_0 has no observation 'joint_vel'"):
        load_demos([syn7], ["robot0_eef_pos", "joint_vel"])
    with pytest.raises(
        DatasetError, match=r"K=500 is longer than every episode \(longest: .*syn7\.hdf5 demo_\d+"
    ):
        load_demos([syn7], KEYS, chunk=500)
    bad = tmp_path / "nan.hdf5"
    with DatasetWriter(bad, env_args={}, problem_info={"language_instruction": "x"}) as w:
        a = np.zeros((20, 7))
        a[5, 2] = np.nan
        w.add(actions=a, states=None, obs={k: np.zeros((20, 3)) for k in KEYS})
        w.commit()
    with pytest.raises(DatasetError, match=r"nan\.hdf5: demo_0/actions has NaN or inf \(first at step 5\)"):
        load_demos([bad], KEYS)


def test_a_barely_moving_state_feature_is_not_blown_up_into_an_episode_id():
    """A resting block's height varies by micrometres between demos (settling noise). Scaled
    by its own std it would become a unit-variance feature that identifies each episode, and
    sit ~10 stds away at run time: its scale is floored at 1e-3 instead. Features that really
    move keep their own std."""
    rng = np.random.default_rng(0)
    moving = rng.normal(0.5, 0.05, size=(400, 1))
    settled = 0.015 + rng.normal(0.0, 1e-5, size=(400, 1))  # ~10 um of settling noise
    constant = np.full((400, 1), 0.04)
    state = np.concatenate([moving, settled, constant], axis=1)
    chunks = rng.normal(size=(400, 4, 2))
    norm = compute_normalization(state, chunks, [0])
    assert norm.state_std[0] == pytest.approx(state[:, 0].std())
    assert norm.state_std[1] == pytest.approx(1e-3) and norm.state_std[2] == pytest.approx(1e-3)
    scaled = (state - norm.state_mean) / norm.state_std
    assert np.abs(scaled[:, 1]).max() < 0.1  # the noise stays near zero, not +-3
    nudged = (np.array([0.5, 0.016, 0.04]) - norm.state_mean) / norm.state_std  # the block moved 1 mm
    assert 0.5 < abs(nudged[1]) < 2.0
