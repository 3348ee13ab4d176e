"""Bundle manifests: round trip, validation, decoding coarse and final chunks."""

import json

import numpy as np
import pytest

from csp_core.bundle import BundleError, Manifest, read_manifest, write_manifest
from csp_core.contract import ObservationField
from csp_core.spectral import dct


def manifest(k=16, split=4):
    return Manifest(
        method="csp",
        chunk=k,
        split=split,
        action_dim=7,
        spectral_dims=list(range(6)),
        control_hz=20.0,
        observation=[ObservationField("robot0_eef_pos", (3,), "float32")],
        normalization={
            "coeff_mean": np.zeros((k, 6)).tolist(),
            "coeff_std": np.ones((k, 6)).tolist(),
            "gripper_mean": [0.0],
            "gripper_std": [1.0],
        },
        language={
            "encoder": "learned",
            "dim": 8,
            "instructions": ["press the C key"],
            "file": "language.npy",
        },
        graphs={"fused": "policy.onnx"},
    )


def test_round_trip_and_missing_graph(tmp_path):
    m = manifest()
    write_manifest(tmp_path, m)
    with pytest.raises(BundleError, match=r"'policy\.onnx' is missing"):
        read_manifest(tmp_path)
    (tmp_path / "policy.onnx").write_bytes(b"")
    back = read_manifest(tmp_path)
    assert back.to_json() == m.to_json() and back.gripper_dims == [6]


def test_bad_manifests_are_named(tmp_path):
    with pytest.raises(BundleError, match=r"no manifest\.json"):
        read_manifest(tmp_path)
    d = manifest().to_json()
    d["schema_version"] = 99
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match="schema_version 99"):
        read_manifest(tmp_path)
    del d["chunk"]
    d["schema_version"] = 1
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match="missing field 'chunk'"):
        read_manifest(tmp_path)


def test_decode_inverts_the_dct_and_coarse_keeps_only_low_band():
    m = manifest()
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(2, 16, 7)).astype(np.float32)
    c = dct(actions[..., :6])
    full = m.decode(c[:, :4], c[:, 4:], actions[..., 6:])
    np.testing.assert_allclose(full, actions, atol=1e-5)
    coarse = m.decode(c[:, :4], None, actions[..., 6:])
    np.testing.assert_allclose(dct(coarse[..., :6])[:, 4:], 0.0, atol=1e-5)
