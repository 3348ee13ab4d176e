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
