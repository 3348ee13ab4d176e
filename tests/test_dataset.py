"""Dataset files: our writer, files written by other tools, and clear errors."""

import json

import h5py
import numpy as np
import pytest

from csp_core.dataset import DatasetError, DatasetFile, DatasetWriter


def write_demo_file(path, n=2, t=12, states=True):
    with DatasetWriter(
        path, env_args={"env_name": "x", "control_hz": 20}, problem_info={"language_instruction": "do it"}
    ) as w:
        for i in range(n):
            w.add(
                actions=np.full((t, 7), i, dtype=np.float32),
                states=np.zeros((t, 5)) if states else None,
                obs={"robot0_eef_pos": np.zeros((t, 3)), "agentview_image": np.zeros((t, 8, 8, 3), np.uint8)},
                attrs={"seed": i},
            )
        w.commit()


def test_round_trip(tmp_path):
    p = tmp_path / "d.hdf5"
    write_demo_file(p)
    with DatasetFile(p) as f:
        assert f.instruction == "do it" and f.env_args["control_hz"] == 20
        assert f.demo_names == ["demo_0", "demo_1"] and f.attrs["total"] == 24
        d = f.load("demo_1")
        assert d.actions.shape == (12, 7) and d.actions[0, 0] == 1 and d.attrs["seed"] == 1
        assert d.obs["agentview_image"].dtype == np.uint8
        assert f.obs_keys() == ["agentview_image", "robot0_eef_pos"]


def test_abandoned_writer_leaves_nothing(tmp_path):
    p = tmp_path / "d.hdf5"
    with pytest.raises(RuntimeError), DatasetWriter(p, env_args={}, problem_info={}) as w:
        w.add(actions=np.zeros((3, 7)), states=None, obs={})
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_reads_a_robomimic_style_file_written_with_h5py(tmp_path):
    p = tmp_path / "libero.hdf5"
    with h5py.File(p, "w") as f:
        g = f.create_group("data")
        g.attrs["env_args"] = json.dumps({"env_name": "LIBERO"})
        g.attrs["problem_info"] = json.dumps({"language_instruction": "open the drawer"})
        for i in (10, 2):  # numeric, not lexical, ordering
            d = g.create_group(f"demo_{i}")
            d.attrs["num_samples"] = 5
            d.create_dataset("actions", data=np.zeros((5, 7)))
            d.create_dataset("obs/joint_states", data=np.zeros((5, 7)))
    with DatasetFile(p) as f:
        assert f.demo_names == ["demo_2", "demo_10"] and f.instruction == "open the drawer"
        assert f.load("demo_10").states is None
        with pytest.raises(DatasetError, match="no 'states'"):
            f.load("demo_2", require_states=True)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: None, "no such dataset file"),
        (lambda p: p.write_bytes(b"not hdf5 at all"), "not a readable HDF5"),
        (lambda p: h5py.File(p, "w").close(), "no 'data' group"),
    ],
)
def test_bad_files_give_one_clear_error(tmp_path, make, match):
    p = tmp_path / "bad.hdf5"
    make(p)
    with pytest.raises(DatasetError, match=match):
        DatasetFile(p)


def test_nan_actions_and_missing_obs_are_named(tmp_path):
    p = tmp_path / "d.hdf5"
    write_demo_file(p)
    with h5py.File(p, "a") as f:
        f["data/demo_1/actions"][3, 2] = np.nan
    with DatasetFile(p) as f:
        with pytest.raises(DatasetError, match=r"demo_1/actions has NaN.*step 3"):
            f.load("demo_1")
        with pytest.raises(DatasetError, match="no observation 'object'"):
            f.load("demo_0", ["object"])


def test_extra_groups_are_written_beside_obs(tmp_path):
    p = tmp_path / "d.hdf5"
    with DatasetWriter(p, env_args={}, problem_info={}) as w:
        w.add(actions=np.zeros((3, 7)), states=None, obs={}, groups={"client": {"latency_ms": np.ones(3)}})
        with pytest.raises(DatasetError, match="collides"):
            w.add(actions=np.zeros((3, 7)), states=None, obs={}, groups={"obs": {"x": np.ones(3)}})
        w.commit()
    with h5py.File(p) as f:
        assert f["data/demo_0/client/latency_ms"].shape == (3,)
        assert list(f["data"]) == ["demo_0"]  # the rejected demo left nothing behind


def test_loaded_demo_has_every_part_in_float64(tmp_path):
    p = tmp_path / "d.hdf5"
    with DatasetWriter(p, env_args={}, problem_info={}, attrs={"robot": "panda"}) as w:
        for i in range(3):  # the third name proves the counter counts
            w.add(
                actions=np.full((4, 7), i, np.float32),
                states=np.full((4, 5), 2.0, np.float32),
                obs={"x": np.arange(4.0)},
                rewards=np.array([0.0, 0.0, 0.0, 1.0]),
                dones=np.array([0, 0, 0, 1]),
            )
        w.commit()
    with DatasetFile(p) as f:
        assert f.demo_names == ["demo_0", "demo_1", "demo_2"] and len(f) == 3 and f.action_dim() == 7
        assert f.attrs["robot"] == "panda" and f.attrs["total"] == 12
        d = f.load("demo_2")
        assert d.name == "demo_2" and len(d) == 4 and d.actions.dtype == np.float64 and d.actions[0, 0] == 2
        assert d.states.dtype == np.float64 and d.states.shape == (4, 5)
        np.testing.assert_array_equal(d.rewards, [0, 0, 0, 1])
        np.testing.assert_array_equal(d.dones, [0, 0, 0, 1])
        assert [demo.name for demo in f] == f.demo_names
        assert f.demo_attrs("demo_0")["num_samples"] == 4
    with h5py.File(p) as f:
        g = f["data/demo_0"]
        assert set(g) == {"actions", "states", "rewards", "dones", "obs"} and g.attrs["num_samples"] == 4


def test_writer_defaults_rewards_and_dones_and_chunks_only_images_per_frame(tmp_path):
    p = tmp_path / "d.hdf5"
    obs = {
        "agentview_image": np.zeros((3, 8, 8, 3), np.uint8),
        "depth": np.zeros((3, 8, 8), np.uint8),  # uint8 but not (T, H, W, 3): stored as is
        "feat": np.zeros((3, 2, 2, 3), np.float32),  # 4-D but not uint8
    }
    with DatasetWriter(p, env_args={}, problem_info={}) as w:
        w.add(actions=np.zeros((3, 7)), states=None, obs=obs)
        w.commit()
    with h5py.File(p) as f:
        g = f["data/demo_0"]
        assert g["rewards"][()].tolist() == [0.0, 0.0, 0.0] and g["dones"].dtype == np.int64
        assert not g["dones"][()].any() and "states" not in g
        img = g["obs/agentview_image"]
        assert img.chunks == (1, 8, 8, 3) and img.compression == "gzip"
        assert g["obs/depth"].chunks is None and g["obs/feat"].chunks is None


def test_writer_refuses_bad_demos_before_writing_anything(tmp_path):
    with pytest.raises(DatasetError, match=r"directory .*missing does not exist"):
        DatasetWriter(tmp_path / "missing" / "d.hdf5", env_args={}, problem_info={})
    p = tmp_path / "d.hdf5"
    with DatasetWriter(p, env_args={}, problem_info={}) as w:
        with pytest.raises(DatasetError, match=r"^obs 'x' has 2 rows, actions 3$"):
            w.add(actions=np.zeros((3, 7)), states=None, obs={"x": np.zeros((2, 1))})
        for name in ("obs", "actions", "states", "rewards", "dones"):
            with pytest.raises(DatasetError, match=rf"extra group '{name}' collides"):
                w.add(actions=np.zeros((3, 7)), states=None, obs={}, groups={name: {"x": np.ones(3)}})
        assert w.count == 0
        w.abort()
        assert not w._h5  # the HDF5 handle is closed, not leaked
        w.abort()  # twice is fine
    assert list(tmp_path.iterdir()) == []


def write_raw(path, demo, actions=None, **extra):
    actions = np.zeros((5, 7)) if actions is None else actions
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        for key, value in extra.pop("attrs", {}).items():
            g.attrs[key] = value
        d = g.create_group(demo)
        d.create_dataset("actions", data=actions, **extra.pop("actions_kw", {}))
        for key, value in extra.items():
            d.create_dataset(key, data=value)


def test_metadata_attrs_bytes_bad_json_and_non_objects(tmp_path):
    p = tmp_path / "d.hdf5"
    info = np.bytes_(json.dumps({"language_instruction": ["open", "the", "drawer"]}))
    write_raw(p, "demo_0", attrs={"problem_info": info})
    with DatasetFile(p) as f:  # bytes attrs (older h5py writers) and word lists both read
        assert f.instruction == "open the drawer" and f.env_args == {} and f.obs_keys() == []
        assert f.action_dim() == 7  # from the first (here: only) demo
    for key in ("env_args", "problem_info"):
        write_raw(p, "demo_0", attrs={key: "{not json"})
        with pytest.raises(DatasetError, match=rf"{p}: data attr '{key}' is not valid JSON"):
            DatasetFile(p)
        write_raw(p, "demo_0", attrs={key: "[1, 2]"})
        with pytest.raises(DatasetError, match=rf"{p}: data attr '{key}' must be a JSON object"):
            DatasetFile(p)
    write_raw(p, "not_a_demo")
    with pytest.raises(DatasetError, match=r"'data' holds no demo_<i> groups"):
        DatasetFile(p)


def test_reader_names_the_file_demo_and_key_in_every_error(tmp_path):
    p = tmp_path / "d.hdf5"
    write_raw(p, "demo_0", states=np.zeros((4, 3)), **{"obs/a": np.zeros((5, 1)), "obs/b": np.zeros((3, 1))})
    with DatasetFile(p) as f:
        assert f.obs_keys("demo_0") == ["a", "b"]
        with pytest.raises(DatasetError, match=rf"^{p}: no demo 'demo_9'$"):
            f.load("demo_9")
        with pytest.raises(DatasetError, match=rf"^{p}: demo_0/states has 4 rows, actions 5$"):
            f.load("demo_0", [])
    write_raw(p, "demo_0", **{"obs/a": np.zeros((5, 1)), "obs/b": np.zeros((3, 1))})
    with DatasetFile(p) as f:
        with pytest.raises(DatasetError, match=rf"^{p}: demo_0 has no observation 'c' \(has: a, b\)$"):
            f.load("demo_0", ["c"])
        with pytest.raises(DatasetError, match=rf"^{p}: demo_0/obs/b has 3 rows, actions 5$"):
            f.load("demo_0")
        assert f.load("demo_0", ["a"]).obs["a"].shape == (5, 1)
    write_raw(p, "demo_0")  # no obs group, no states, rewards or dones
    with DatasetFile(p) as f:
        d = f.load("demo_0")
        assert d.obs == {} and d.states is None and d.rewards is None and d.dones is None
        with pytest.raises(DatasetError, match=r"has no observation 'a' \(has: none\)$"):
            f.load("demo_0", ["a"])
    with h5py.File(p, "w") as h:
        h.create_group("data/demo_0")
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=rf"^{p}: demo_0 has no 'actions'$"):
        f.load("demo_0")


@pytest.mark.parametrize(
    ("actions", "ok"),
    [(np.zeros((1, 7)), True), (np.zeros((0, 7)), False), (np.zeros(5), False), (np.zeros((2, 3, 4)), False)],
)
def test_actions_must_be_a_non_empty_two_d_array(tmp_path, actions, ok):
    p = tmp_path / "d.hdf5"
    write_raw(p, "demo_0", actions=actions)
    with DatasetFile(p) as f:
        if ok:
            assert len(f.load("demo_0")) == 1  # a one-step demo is a demo
        else:
            with pytest.raises(DatasetError, match=r"demo_0/actions must be a non-empty \(T, A\) array, got"):
                f.load("demo_0")


def test_corrupt_action_bytes_are_a_dataset_error_naming_the_demo(tmp_path):
    p = tmp_path / "d.hdf5"
    kw = {"chunks": (5, 7), "compression": "gzip"}
    write_raw(p, "demo_0", actions=np.random.default_rng(0).normal(size=(5, 7)), actions_kw=kw)
    with h5py.File(p) as f:
        info = f["data/demo_0/actions"].id.get_chunk_info(0)
    raw = bytearray(p.read_bytes())
    raw[info.byte_offset : info.byte_offset + info.size] = b"\xff" * info.size
    p.write_bytes(bytes(raw))
    with DatasetFile(p) as f, pytest.raises(DatasetError, match=rf"^{p}: demo_0/actions is unreadable \("):
        f.load("demo_0")


def test_unknown_image_filter_names_the_choices(tmp_path):
    with pytest.raises(
        DatasetError, match=r"^unknown image filter 'zstd' \(choose from none, lzf, gzip1, gzip4, gzip9\)$"
    ):
        DatasetWriter(tmp_path / "d.hdf5", env_args={}, problem_info={}, image_filter="zstd")
    assert list(tmp_path.iterdir()) == []
