"""Hostile policy bundles (issue 23 findings 7 and 8): manifest file names out of the bundle
(``..``, absolute, symlinks) and manifests or language tables that declare sizes nobody
can allocate. Each test writes the real attack bundle; without the fix the outside file is
loaded (its MARK rows become the language table) or the reader builds what the file asks."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from csp_core.bundle import (
    MAX_ACTION_DIM,
    MAX_CHUNK,
    MAX_MANIFEST_BYTES,
    BundleError,
    Manifest,
    check_graph_shapes,
    load_language_table,
    load_text_encoder,
    read_manifest,
    write_manifest,
)
from csp_core.contract import ObservationField
from csp_core.safe_paths import UnsafePathError, check_relative, resolve_inside

MARK = 4242.0
ROOT = Path(__file__).resolve().parents[1]


def _manifest(**change) -> Manifest:
    m = Manifest(
        method="csp", chunk=16, split=4, action_dim=7, spectral_dims=list(range(6)), control_hz=20.0,
        observation=[ObservationField("robot0_eef_pos", (3,), "float32")],
        normalization={"coeff_mean": 0.0, "coeff_std": 1.0, "gripper_mean": [0.0], "gripper_std": [1.0]},
        language={"encoder": "learned", "dim": 4, "instructions": ["a", "b"], "file": "language.npy"},
        graphs={"fused": "policy.onnx"},
    )  # fmt: skip
    for k, v in change.items():
        setattr(m, k, v)
    return m


@pytest.fixture
def bundle(tmp_path):
    """A valid bundle in tmp/bundle, and a secret directory beside it."""
    b = tmp_path / "bundle"
    b.mkdir()
    write_manifest(b, _manifest())
    (b / "policy.onnx").write_bytes(b"onnx")
    np.save(b / "language.npy", np.zeros((2, 4), np.float32))
    secret = tmp_path / "secret"
    secret.mkdir()
    np.save(secret / "table.npy", np.full((2, 4), MARK, np.float32))
    (secret / "model.onnx").write_bytes(b"someone else's model")
    assert read_manifest(b).graphs == {"fused": "policy.onnx"}
    return b


def _edit(b: Path, fn) -> None:
    d = json.loads((b / "manifest.json").read_text())
    fn(d)
    (b / "manifest.json").write_text(json.dumps(d))


@pytest.mark.parametrize("how", ["up", "absolute"])
def test_graph_names_out_of_the_bundle_are_refused(bundle, how):
    name = "../secret/model.onnx" if how == "up" else str(bundle.parent / "secret/model.onnx")
    _edit(bundle, lambda d: d["graphs"].update(fused=name))
    match = r"goes up with '\.\.'" if how == "up" else r"is absolute"
    with pytest.raises(BundleError, match=rf"graphs\.fused must be a path inside the bundle: path .*{match}"):
        read_manifest(bundle)


def test_a_graph_symlinked_out_of_the_bundle_is_refused(bundle):
    (bundle / "policy.onnx").unlink()
    (bundle / "policy.onnx").symlink_to(bundle.parent / "secret/model.onnx")
    with pytest.raises(BundleError, match=r"graphs\.fused must be a path inside.*symlink out of the folder"):
        read_manifest(bundle)


@pytest.mark.parametrize("how", ["up", "absolute", "symlink"])
def test_language_file_out_of_the_bundle_is_refused(bundle, how):
    secret = bundle.parent / "secret/table.npy"
    if how == "symlink":
        (bundle / "language.npy").unlink()
        (bundle / "language.npy").symlink_to(secret)
    else:
        name = "../secret/table.npy" if how == "up" else str(secret)
        _edit(bundle, lambda d: d["language"].update(file=name))
    with pytest.raises(BundleError, match=r"language\.file must be a path inside the bundle"):
        load_language_table(bundle, read_manifest(bundle))


def test_a_symlink_inside_the_bundle_still_loads(bundle):
    (bundle / "language.npy").rename(bundle / "real.npy")
    (bundle / "language.npy").symlink_to("real.npy")
    (bundle / "policy.onnx").rename(bundle / "graphs.onnx")
    (bundle / "policy.onnx").symlink_to(bundle / "graphs.onnx")  # absolute target, inside
    assert load_language_table(bundle, read_manifest(bundle)).shape == (2, 4)


def test_encoder_and_tokenizer_symlinked_out_are_refused(bundle):
    lang = {"free_text": True, "encoder_file": "language/encoder.onnx",
            "tokenizer_file": "language/tokenizer.json", "max_tokens": 16}  # fmt: skip
    _edit(bundle, lambda d: d["language"].update(lang))
    (bundle / "language").mkdir()
    (bundle / "language/encoder.onnx").symlink_to(bundle.parent / "secret/model.onnx")
    (bundle / "language/tokenizer.json").write_text("{}")
    with pytest.raises(BundleError, match=r"language\.encoder_file must be a path inside.*symlink out"):
        read_manifest(bundle)
    m = Manifest.from_json(json.loads((bundle / "manifest.json").read_text()))
    with pytest.raises(BundleError, match=r"language\.encoder_file must be a path inside.*symlink out"):
        load_text_encoder(bundle, m)


def test_a_manifest_json_symlinked_out_is_refused(bundle):
    (bundle.parent / "secret/manifest.json").write_text((bundle / "manifest.json").read_text())
    (bundle / "manifest.json").unlink()
    (bundle / "manifest.json").symlink_to(bundle.parent / "secret/manifest.json")
    with pytest.raises(BundleError, match=r"manifest\.json must be a path inside.*symlink out"):
        read_manifest(bundle)


# -- sizes ---------------------------------------------------------------------------------
def _limited(code: str, limit_gib: float = 1.5) -> subprocess.CompletedProcess:
    cap = int(limit_gib * 2**30)

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True, text=True, timeout=60, preexec_fn=limit, env=env, cwd=ROOT,
    )  # fmt: skip


def test_an_action_dim_of_a_billion_is_refused_before_anything_is_built(bundle):
    _edit(bundle, lambda d: d.update(action_dim=10**9))
    out = _limited(
        f"""
        from csp_core.bundle import BundleError, read_manifest
        try:
            m = read_manifest({str(bundle)!r})
            m.spec()  # what a server announces: gripper_dims of 10**9 - 6 dims
            print("LOADED")
        except BundleError as exc:
            print("REFUSED", exc)
        """
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "REFUSED" in out.stdout and "action_dim must be an integer >= 1 and <= 1024" in out.stdout


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"action_dim": MAX_ACTION_DIM + 1}, r"action_dim must be an integer >= 1 and <= 1024, got 1025"),
        ({"chunk": MAX_CHUNK + 1, "split": 4}, r"chunk must be an integer >= 1 and <= 4096, got 4097"),
        ({"spectral_dims": [0, 0, 1]}, r"spectral_dims \[0, 0, 1\] repeat a dimension"),
        ({"control_hz": 0.0}, r"control_hz must be a finite number > 0, got 0\.0"),
        ({"control_hz": float("nan")}, r"control_hz must be a finite number > 0, got nan"),
        (
            {"observation": [ObservationField("cam", (1 << 14, 1 << 14, 3), "uint8")]},
            r"observation 'cam' has shape \[16384, 16384, 3\]",
        ),
        ({"observation": [ObservationField("x", (0,), "float32")]}, r"every dim must be >= 1"),
        ({"observation": [ObservationField(f"k{i}", (1,), "float32") for i in range(257)]}, r"at most 256"),
    ],
)
def test_manifest_dimensions_are_bounded(change, match):
    with pytest.raises(BundleError, match=match):
        _manifest(**change).validate()


def test_the_bounds_themselves_are_accepted():
    _manifest(action_dim=MAX_ACTION_DIM, spectral_dims=[0, MAX_ACTION_DIM - 1]).validate()
    _manifest(chunk=MAX_CHUNK, split=1).validate()
    _manifest(observation=[ObservationField("cam", (4096, 4096, 3), "uint8")]).validate()
    m = _manifest(language={"encoder": "x", "dim": 1 << 16, "instructions": [], "file": "language.npy"})
    m.validate()
    m.language["dim"] = (1 << 16) + 1
    with pytest.raises(BundleError, match=r"language\.dim must be an integer >= 1 and <= 65536"):
        m.validate()


def test_an_oversized_manifest_file_is_refused_before_parsing(bundle):
    with open(bundle / "manifest.json", "ab") as f:
        f.truncate(MAX_MANIFEST_BYTES + 1)
    with pytest.raises(BundleError, match=rf"{MAX_MANIFEST_BYTES + 1} bytes, a manifest is at most"):
        read_manifest(bundle)


def test_a_language_table_header_declaring_a_terabyte_is_refused_before_reading(bundle):
    """A 128-byte .npy whose header says (2, 10**11) float32: the rows are never read."""
    p = bundle / "language.npy"
    with open(p, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f4", "fortran_order": False, "shape": (2, 10**11)}
        )
    assert p.stat().st_size < 200
    with pytest.raises(BundleError, match=r"expected \(2, D\) embeddings, got \(2, 100000000000\)"):
        load_language_table(bundle, read_manifest(bundle))


# -- the one implementation ------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("", "non-empty"),
        (None, "non-empty"),
        ("a/../b", r"goes up"),
        ("..", r"goes up"),
        ("a\\..\\b", r"goes up"),
        ("/etc/passwd", r"absolute"),
        ("\\\\server\\share", r"absolute"),
        ("a\x00b", "NUL"),
    ],
)
def test_check_relative_refuses(name, match):
    with pytest.raises(UnsafePathError, match=match):
        check_relative(name, "f")


def test_resolve_inside_follows_symlinks_and_loops(tmp_path):
    (tmp_path / "root/sub").mkdir(parents=True)
    (tmp_path / "root/in").symlink_to("sub")
    (tmp_path / "root/out").symlink_to(tmp_path)
    (tmp_path / "root/loop").symlink_to("loop")
    assert resolve_inside(tmp_path / "root", "in/x", "f") == tmp_path / "root/in/x"
    assert resolve_inside(tmp_path / "root", "..data/x", "f") == tmp_path / "root/..data/x"  # not '..'
    with pytest.raises(UnsafePathError, match="outside"):
        resolve_inside(tmp_path / "root", "out/elsewhere", "f")
    with pytest.raises(UnsafePathError):
        resolve_inside(tmp_path / "root", "loop/x", "f")


def _tiny_graph(path: Path, a: int) -> None:
    """A fused graph whose declared ``actions`` output is (B, 16, a)."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    zeros = helper.make_tensor("z", TensorProto.FLOAT, [1, 16, a], [0.0] * (16 * a))
    graph = helper.make_graph(
        [helper.make_node("Constant", [], ["actions"], value=zeros)],
        "tiny",
        [
            helper.make_tensor_value_info("obs.robot0_eef_pos", TensorProto.FLOAT, ["B", 3]),
            helper.make_tensor_value_info("lang", TensorProto.FLOAT, ["B", 4]),
        ],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", 16, a])],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)


@pytest.mark.parametrize(("graph_a", "ok"), [(7, True), (9, False), (5, False)])
def test_graph_shapes_declared_by_onnxruntime_must_match_the_manifest(tmp_path, graph_a, ok):
    from csp_core.onnx_sessions import open_session

    _tiny_graph(tmp_path / "policy.onnx", graph_a)
    # the project's one way to open a session: a raw InferenceSession with its own threads
    # fails once another test has made the process-wide pool
    sess = open_session(tmp_path / "policy.onnx", providers=["CPUExecutionProvider"], intra_op_threads=1)
    declared = {a.name: a.shape for a in (*sess.get_inputs(), *sess.get_outputs())}
    assert declared["actions"][1:] == [16, graph_a]  # onnxruntime's view of the graph
    if ok:
        check_graph_shapes(_manifest(), "fused", declared)
    else:
        with pytest.raises(
            BundleError, match=rf"'fused' declares actions as \[1, 16, {graph_a}\].*\['B', 16, 7\]"
        ):
            check_graph_shapes(_manifest(), "fused", declared)


def test_graph_shape_ranks_and_observation_dims_are_compared():
    m = _manifest()
    check_graph_shapes(m, "fused", {"obs.robot0_eef_pos": [None, 3], "other": [5]})  # unknown names ignored
    with pytest.raises(BundleError, match=r"obs\.robot0_eef_pos as \[1, 4\]"):
        check_graph_shapes(m, "fused", {"obs.robot0_eef_pos": [1, 4]})
    with pytest.raises(BundleError, match=r"coeff_low as \['B', 4\]"):
        check_graph_shapes(m, "low", {"coeff_low": ["B", 4]})  # rank 2 for (B, split, S)
    check_graph_shapes(m, "low", {"coeff_low": ["B", 4, 6], "gripper": ["B", 16, 1]})
    with pytest.raises(BundleError, match=r"lang as \['B', 8\]"):
        check_graph_shapes(m, "high", {"lang": ["B", 8]})


def test_the_runtime_refuses_a_manifest_whose_sizes_its_graphs_do_not_fix(tmp_path):
    """The check is wired into the local backend: a manifest that claims 5 numbers for an
    observation the graphs take as 3 is refused when the graphs are opened, naming the graph,
    instead of failing (or silently padding) at the first request."""
    sys.path.insert(0, str(ROOT / "tests"))
    from support.bundles import build_bundle

    from csp_core.runtime import BundleRuntime

    b = tmp_path / "b"
    build_bundle(b)
    BundleRuntime(b).open()  # the genuine bundle loads
    raw = json.loads((b / "manifest.json").read_text())
    raw["observation"]["shapes"]["robot0_eef_pos"] = [5]
    (b / "manifest.json").write_text(json.dumps(raw))
    lied = r"graph '(low|high|fused)' declares obs.robot0_eef_pos as \['B', 3\]"
    with pytest.raises(BundleError, match=lied):
        BundleRuntime(b).open()


@pytest.mark.parametrize(
    ("field", "value"), [("action_dim", 7.5), ("action_dim", True), ("chunk", "16"), ("split", 4.0)]
)
def test_manifest_integers_must_be_integers_not_floats_bools_or_strings(bundle, field, value):
    """``int()`` took 7.5 as 7: a manifest whose action_dim is 7.5 was loaded and served."""
    raw = json.loads((bundle / "manifest.json").read_text())
    raw[field] = value
    (bundle / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match=rf"{field} must be an integer"):
        read_manifest(bundle)


def test_a_deeply_nested_manifest_is_refused_naming_the_file(bundle):
    (bundle / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(BundleError, match=r"manifest.json: nested too deeply"):
        read_manifest(bundle)
