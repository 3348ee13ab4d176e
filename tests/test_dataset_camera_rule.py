"""One rule for "is this observation a camera", the same for training and for conversion.

Before, csp-train's loader called a float ``agentview_image`` or a one-channel ``(T, H, W, 1)``
array a camera (and refused it), while ``csp-data convert`` called them low-dim features and
wrote a LeRobot dataset with a 12,288-wide ``observation.agentview_image`` vector.
"""

import numpy as np
import pytest
from support.demo_data import ENV_ARGS

from csp_core.dataset import DatasetError, DatasetWriter, camera_problem, meant_as_camera
from csp_core.formats.convert import hdf5_to_lerobot

T = 6


def _file(path, key, arr):
    with DatasetWriter(path, env_args=ENV_ARGS, problem_info={"language_instruction": "reach"}) as w:
        obs = {"robot0_eef_pos": np.zeros((T, 3), np.float32), key: arr}
        w.add(actions=np.zeros((T, 7)), states=np.zeros((T, 4)), obs=obs)
        w.commit()
    return path


BAD_CAMERAS = {
    "float_named_image": ("agentview_image", np.zeros((T, 16, 16, 3), np.float32)),
    "one_channel_by_shape": ("depth", np.zeros((T, 16, 16, 1), np.uint8)),
    "gray_named_image": ("wrist_image", np.zeros((T, 16, 16), np.uint8)),
}


@pytest.mark.parametrize("case", list(BAD_CAMERAS))
def test_a_malformed_camera_is_refused_by_training_and_by_conversion_alike(tmp_path, case):
    from csp_training.data import load_demos

    key, arr = BAD_CAMERAS[case]
    src = _file(tmp_path / "d.hdf5", key, arr)
    with pytest.raises(DatasetError, match=f"{key} is a camera but has dtype") as train_err:
        load_demos([src], ["robot0_eef_pos", key])
    assert "uint8 (T, H, W, 3)" in str(train_err.value)
    with pytest.raises(DatasetError, match=f"obs/{key} is a camera but has dtype"):
        hdf5_to_lerobot([src], tmp_path / "out")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.parquet"))


def test_the_rule_itself():
    rgb = np.zeros((T, 8, 8, 3), np.uint8)
    assert meant_as_camera("agentview_image", rgb) and camera_problem("k", rgb) is None
    assert meant_as_camera("cam", rgb)  # by shape, whatever the name
    assert meant_as_camera("x_image", np.zeros((T, 3)))  # by name, whatever the shape
    assert not meant_as_camera("robot0_eef_pos", np.zeros((T, 3)))
    assert not meant_as_camera("object", np.zeros((T, 4, 4)))  # a (T, a, b) low-dim block
    assert "dtype float32" in camera_problem("k", rgb.astype(np.float32))
    assert camera_problem("k", rgb[..., :1]) is not None


def test_a_good_camera_still_converts_as_a_video(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (T, 16, 16, 3), dtype=np.uint8)
    src = _file(tmp_path / "d.hdf5", "agentview_image", rgb)
    hdf5_to_lerobot([src], tmp_path / "out")
    import json

    info = json.loads((tmp_path / "out" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.agentview"]["dtype"] == "video"
    assert "observation.agentview_image" not in info["features"]
