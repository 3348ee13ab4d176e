"""Bundle manifests: round trip, validation, decoding coarse and final chunks."""

import json

import numpy as np
import pytest

from csp_core.bundle import BundleError, Manifest, load_language_table, read_manifest, write_manifest
from csp_core.contract import ObservationField
from csp_core.runtime import ChunkDecoder
from csp_core.spectral import dct, idct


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
    full = ChunkDecoder(m).decode(c[:, :4], c[:, 4:], actions[..., 6:])
    np.testing.assert_allclose(full, actions, atol=1e-5)
    coarse = ChunkDecoder(m).decode(c[:, :4], None, actions[..., 6:])
    np.testing.assert_allclose(dct(coarse[..., :6])[:, 4:], 0.0, atol=1e-5)


def stats_manifest(k=16, split=4, seed=0):
    rng = np.random.default_rng(seed)
    m = manifest(k, split)
    m.normalization = {
        "coeff_mean": rng.normal(size=(k, 6)).tolist(),
        "coeff_std": rng.uniform(0.5, 2.0, size=(k, 6)).tolist(),
        "gripper_mean": [0.3],
        "gripper_std": [1.7],  # not a power of two: float32 vs float64 products differ
    }
    return m


def test_decode_undoes_the_normalization_of_coefficients_and_gripper():
    m = stats_manifest()
    n = m.normalization
    mean, std = np.array(n["coeff_mean"]), np.array(n["coeff_std"])
    rng = np.random.default_rng(1)
    low, high = rng.normal(size=(2, 4, 6)), rng.normal(size=(2, 12, 6))
    grip = rng.normal(size=(2, 16, 1))
    out = ChunkDecoder(m).decode(low.astype(np.float32), high.astype(np.float32), grip.astype(np.float32))
    assert out.dtype == np.float32 and out.shape == (2, 16, 7)
    want = idct(np.concatenate([low, high], axis=1) * std + mean)
    np.testing.assert_allclose(out[..., :6], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[..., 6:], grip * 1.7 + 0.3, rtol=1e-6)
    coarse = ChunkDecoder(m).decode(low.astype(np.float32), None, grip.astype(np.float32))
    want_coarse = idct(np.concatenate([low, np.zeros((2, 12, 6))], axis=1) * std + mean)
    np.testing.assert_allclose(coarse[..., :6], want_coarse, rtol=1e-5, atol=1e-5)  # high band at its mean


def test_spec_is_what_the_server_announces():
    m = manifest()
    m.model_version = "v7"
    m.extra = {"action_names": ["vx", "vy", "vz", "wx", "wy", "wz", "grip"]}
    s = m.spec()
    assert (s.chunk, s.control_hz, s.action_dim, s.split, s.method, s.model_version) == (
        16,
        20.0,
        7,
        4,
        "csp",
        "v7",
    )
    assert s.spectral_dims == (0, 1, 2, 3, 4, 5) and s.gripper_dims == (6,) and s.max_batch == 0
    assert s.observation == (ObservationField("robot0_eef_pos", (3,), "float32"),)
    assert s.instructions == ("press the C key",) and not s.coarse_available  # fused only
    assert s.action_names == ("vx", "vy", "vz", "wx", "wy", "wz", "grip")
    assert m.spec(max_batch=8).max_batch == 8
    m.extra = {"action_layout": ["a", 2]}
    assert m.spec().action_names == ("a", "2")
    m.extra = {"action_names": "vx,vy"}  # not a list: no names rather than one per character
    assert m.spec().action_names == ()
    m.extra = {}
    assert m.spec().action_names == ()
    m.graphs = {"fused": "policy.onnx", "low": "low.onnx", "high": "high.onnx"}
    assert m.spec().coarse_available
    m.split, m.graphs = None, {"fused": "policy.onnx"}
    assert m.spec().split == 0  # time_chunk: no split on the wire


def test_from_json_fills_defaults_and_keeps_image_fields():
    m = manifest()
    m.observation.append(ObservationField("agentview_image", (32, 32, 3), "uint8"))
    d = m.to_json()
    del d["model_version"], d["extra"]
    back = Manifest.from_json(d)
    assert back.model_version == "0" and back.extra == {}
    assert back.observation[1] == ObservationField("agentview_image", (32, 32, 3), "uint8")
    chunked = manifest(split=None)
    chunked.method = "time_chunk"
    again = Manifest.from_json(chunked.to_json())
    assert again.split is None and not again.has_stages
    d = manifest().to_json()
    del d["chunk"]
    with pytest.raises(BundleError, match=r"^manifest: missing field 'chunk'$"):
        Manifest.from_json(d)
    d = manifest().to_json()
    d["chunk"] = "sixteen"
    with pytest.raises(
        BundleError, match=r"^manifest: malformed field \(chunk must be an integer, got 'sixt"
    ):
        Manifest.from_json(d)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"chunk": 0, "split": None}, r"^manifest: chunk must be >= 1$"),
        ({"split": 0}, r"^manifest: split 0 not in \(0, chunk=16\)$"),
        ({"split": 16}, r"^manifest: split 16 not in \(0, chunk=16\)$"),
        ({"spectral_dims": [0, 7]}, r"^manifest: spectral_dims \[0, 7\] out of range for action_dim 7$"),
        ({"spectral_dims": [-1]}, r"out of range for action_dim 7"),
        ({"graphs": {}}, r"^manifest: no graphs listed$"),
    ],
)
def test_validate_refuses_inconsistent_manifests(change, match):
    m = manifest()
    for key, value in change.items():
        setattr(m, key, value)
    with pytest.raises(BundleError, match=match):
        m.validate()


def test_validate_accepts_the_edges():
    for k, split in ((1, None), (16, 1), (16, 15), (2, 1)):
        m = manifest(k, split)
        m.validate()
    m = manifest()
    m.spectral_dims = [0, 6]
    m.validate()


def test_read_manifest_errors_name_the_path(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(BundleError, match=rf"^{f}: not a bundle directory$"):
        read_manifest(f)
    (tmp_path / "manifest.json").write_text("{oops")
    with pytest.raises(BundleError, match=rf"^{tmp_path / 'manifest.json'}: invalid JSON \("):
        read_manifest(tmp_path)
    d = manifest().to_json()
    d["split"] = 99
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=rf"^{tmp_path / 'manifest.json'}: split 99 not in"):
        read_manifest(tmp_path)
    del d["graphs"]
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=rf"^{tmp_path / 'manifest.json'}: missing field 'graphs'$"):
        read_manifest(tmp_path)


def test_write_manifest_makes_parents_and_a_readable_file(tmp_path):
    out = tmp_path / "a" / "b"
    path = write_manifest(out, manifest())
    assert path == out / "manifest.json" and not (out / ".manifest.json.tmp").exists()
    assert path.read_text().startswith('{\n  "method": "csp",\n')  # indented for people to read
    with pytest.raises(BundleError, match="no graphs"):
        bad = manifest()
        bad.graphs = {}
        write_manifest(tmp_path / "c", bad)
    assert not (tmp_path / "c").exists()


def test_language_table_is_float32_row_aligned_and_never_unpickled(tmp_path):
    m = manifest()
    m.language = {**m.language, "instructions": ["a", "b"], "file": "lang.npy"}
    np.save(tmp_path / "lang.npy", np.ones((2, 8)))
    table = load_language_table(tmp_path, m)
    assert table.dtype == np.float32 and table.shape == (2, 8)
    m.language["file"] = "missing.npy"
    with pytest.raises(BundleError, match=rf"^{tmp_path / 'missing.npy'}: language table missing$"):
        load_language_table(tmp_path, m)
    del m.language["file"]  # the default name
    np.save(tmp_path / "language.npy", np.ones((2, 3), np.float32))
    assert load_language_table(tmp_path, m).shape == (2, 3)
    for bad in (np.ones((3, 8)), np.ones(2), np.ones((2, 8, 1))):
        np.save(tmp_path / "language.npy", bad)
        with pytest.raises(BundleError, match=r"language\.npy: expected \(2, D\) embeddings, got \("):
            load_language_table(tmp_path, m)
    np.save(tmp_path / "language.npy", np.array([{"x": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="allow_pickle"):
        load_language_table(tmp_path, m)


def test_decode_is_float32_arithmetic_bit_for_bit():
    """The server's staged path, csp-eval and the exporter's parity check compare against this
    decode: its arithmetic is float32 throughout, so they agree exactly, not approximately."""
    m = stats_manifest(seed=2)
    n = m.normalization
    rng = np.random.default_rng(3)
    low = rng.normal(size=(3, 4, 6)).astype(np.float32)
    high = rng.normal(size=(3, 12, 6)).astype(np.float32)
    grip = rng.normal(size=(3, 16, 1)).astype(np.float32)
    f32 = np.float32
    coeffs = np.concatenate([low, high], axis=1) * np.asarray(n["coeff_std"], f32) + np.asarray(
        n["coeff_mean"], f32
    )
    want = idct(coeffs.astype(f32))
    grip_want = grip * np.asarray(n["gripper_std"], f32) + np.asarray(n["gripper_mean"], f32)
    out = ChunkDecoder(m).decode(low, high, grip)
    np.testing.assert_array_equal(out[..., :6], want)
    np.testing.assert_array_equal(out[..., 6:], grip_want)


def test_from_json_reads_model_version_and_extra_back():
    m = manifest()
    m.model_version = "v9"
    m.extra = {"action_names": ["vx"], "trained_on": "peg_insert"}
    back = Manifest.from_json(json.loads(json.dumps(m.to_json())))
    assert back.model_version == "v9" and back.extra == m.extra and back.schema_version == 1


def test_a_language_table_of_integers_is_refused(tmp_path):
    from csp_core.bundle import load_language_table

    m = manifest()
    write_manifest(tmp_path, m)
    np.save(tmp_path / "language.npy", np.ones((1, 8), np.int64))
    with pytest.raises(BundleError, match=r"language\.npy: expected a float array of embeddings"):
        load_language_table(tmp_path, m)
