"""``csp-triton repo``: both repository kinds, every config.pbtxt parsed with tritonclient's
model-config protobuf (as Triton parses it), versions, and the CLI's error policy.

The ``onnxruntime`` kind is for NVIDIA's Triton container on GPU hosts; it is validated here
statically (no ONNX Runtime backend in the wheel's tritonserver); the ``python`` kind also
runs for real in ``test_triton_gateway.py``.
"""

import json

import pytest
from support import FixtureConfig, build_bundle

pytest.importorskip(
    "tritonclient.grpc",
    reason="needs tritonclient (pip install --no-deps -c constraints/dev.txt tritonclient)",
)

from tritonclient.grpc import model_config_pb2 as mc

from csp_core.bundle import load_language_table, read_manifest
from csp_server.triton.cli import main
from csp_server.triton.repository import decode_fingerprint, parse_config

MODELS = ("csp_low", "csp_high", "csp_fused", "csp_stages")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"cam": (24, 24)}, hidden=32))
    return d


def configs(repo):
    return {m: parse_config((repo / m / "config.pbtxt").read_text()) for m in MODELS}


def params(cfg):
    return {k: v.string_value for k, v in cfg.parameters.items()}


def test_onnxruntime_repository_parses_and_wires_the_ensemble(bundle, tmp_path, capsys):
    repo = tmp_path / "repo"
    flags = "--gpus 0,1 --instances 2 --tensorrt --max-batch 32 --max-queue-delay-us 250 --threads 2 --json"
    code = main(["repo", "--bundle", str(bundle), "--out", str(repo), *flags.split()])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["version"] == 1 and summary["kind"] == "onnxruntime"
    cfgs = configs(repo)
    m = read_manifest(bundle)
    fp = decode_fingerprint(m, load_language_table(bundle, m))
    for name in ("csp_low", "csp_high", "csp_fused"):
        c = cfgs[name]
        assert (
            c.name == name and c.platform == "onnxruntime_onnx" and c.default_model_filename == "model.onnx"
        )
        assert (repo / name / "1" / "model.onnx").is_file()
        assert c.max_batch_size == 32 and c.dynamic_batching.max_queue_delay_microseconds == 250
        assert not c.dynamic_batching.HasField("default_queue_policy")  # opt-in: --queue-timeouts
        (group,) = c.instance_group
        assert (
            group.kind == mc.ModelInstanceGroup.KIND_GPU and list(group.gpus) == [0, 1] and group.count == 2
        )
        (acc,) = c.optimization.execution_accelerators.gpu_execution_accelerator
        assert acc.name == "tensorrt" and acc.parameters["precision_mode"] == "FP16"
        p = params(c)
        assert p["csp_fingerprint"] == fp and p["csp_model_version"] == m.model_version
        assert json.loads(p["csp_manifest"])["chunk"] == m.chunk
        assert p["intra_op_thread_count"] == "2"
        assert c.version_policy.latest.num_versions == 1
    low, high = cfgs["csp_low"], cfgs["csp_high"]
    assert [i.name for i in low.input] == [*(f"obs.{o.key}" for o in m.observation), "lang"]
    image = next(i for i in low.input if i.name == "obs.cam")
    assert image.data_type == mc.TYPE_UINT8 and list(image.dims) == [24, 24, 3]
    assert {o.name: list(o.dims) for o in low.output} == {"coeff_low": [4, 6], "gripper": [16, 1]}
    assert "coeff_low" in {i.name for i in high.input}
    ens = cfgs["csp_stages"]
    assert ens.platform == "ensemble" and not ens.instance_group
    step_low, step_high = ens.ensemble_scheduling.step
    assert (step_low.model_name, step_high.model_name) == ("csp_low", "csp_high")
    assert step_low.model_version == step_high.model_version == 1  # one chunk, one version
    assert dict(step_high.input_map)["coeff_low"] == dict(step_low.output_map)["coeff_low"]
    assert {o.name for o in ens.output} == {"coeff_low", "gripper", "coeff_high"}
    assert (repo / "csp_stages" / "1").is_dir()


def test_python_repository_and_versions(bundle, tmp_path):
    repo = tmp_path / "repo"
    env = tmp_path / "env"
    args = ["repo", "--bundle", str(bundle), "--out", str(repo), "--kind", "python", "--gpus", "none"]
    assert main([*args, "--execution-env", str(env)]) == 0
    cfgs = configs(repo)
    c = cfgs["csp_low"]
    assert c.backend == "python" and not c.platform
    assert c.instance_group[0].kind == mc.ModelInstanceGroup.KIND_CPU
    p = params(c)
    assert p["EXECUTION_ENV_PATH"] == str(env) and p["csp_graph"] == "low.onnx" and p["csp_role"] == "low"
    assert (repo / "csp_low" / "1" / "model.py").is_file() and (repo / "csp_low" / "1" / "low.onnx").is_file()
    compile((repo / "csp_fused" / "1" / "model.py").read_text(), "model.py", "exec")
    # a second run adds version 2 of every model; the ensemble now pins version 2
    assert main(args) == 0
    assert all((repo / m / "2").is_dir() for m in MODELS)
    assert all(s.model_version == 2 for s in configs(repo)["csp_stages"].ensemble_scheduling.step)
    # default instance kind: KIND_AUTO (GPU when the host has one); the queue policy on request
    auto = tmp_path / "auto"
    assert main(["repo", "--bundle", str(bundle), "--out", str(auto), "--queue-timeouts"]) == 0
    fused = configs(auto)["csp_fused"]
    assert fused.instance_group[0].kind == mc.ModelInstanceGroup.KIND_AUTO
    policy = fused.dynamic_batching.default_queue_policy
    assert policy.allow_timeout_override and policy.timeout_action == mc.ModelQueuePolicy.REJECT


def test_cli_errors_are_one_line(bundle, tmp_path, capsys):
    repo = tmp_path / "repo"
    assert main(["repo", "--bundle", str(bundle), "--out", str(repo), "--model-version", "3"]) == 0
    capsys.readouterr()
    assert main(["repo", "--bundle", str(bundle), "--out", str(repo), "--model-version", "3"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "version 3 already exists" in err and len(err.splitlines()) == 1
    assert main(["repo", "--bundle", str(tmp_path / "nope"), "--out", str(repo)]) == 1
    assert main(["repo", "--bundle", str(bundle), "--out", str(repo), "--execution-env", "/x"]) == 2
    assert main(["repo", "--bundle", str(bundle), "--out", str(repo), "--gpus", "a,b"]) == 2
    assert main(["repo", "--bundle", str(bundle), "--out", str(repo), "--max-batch", "0"]) == 2


def test_bad_config_text_is_refused():
    with pytest.raises(Exception, match="max_batch"):
        parse_config('name: "x" max_batch: 3')


def test_fingerprint_follows_what_the_gateway_relies_on(bundle, tmp_path):
    m = read_manifest(bundle)
    table = load_language_table(bundle, m)
    fp = decode_fingerprint(m, table)
    assert decode_fingerprint(m, table.copy()) == fp
    assert decode_fingerprint(m, table + 1e-3) != fp  # another language table
    m.model_version = "something-else"  # the version string alone does not matter
    assert decode_fingerprint(m, table) == fp
    m.normalization = {**m.normalization, "gripper_std": [2.0]}
    assert decode_fingerprint(m, table) != fp
