"""csp-eval: closed-loop rollouts through onnxruntime, Wilson intervals, horizon, video."""

import json
import math

import cv2
import pytest

from csp_training.eval import evaluate, wilson_interval
from csp_training.eval_cli import main
from csp_training.export import export_bundle
from csp_training.synthetic import record_synthetic
from csp_training.trainer import TrainRequest, train

SIM_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    data = record_synthetic(d / "reach.hdf5", episodes=20, seed=0)
    out = {}
    for name, steps, keys in (("trained", 250, None), ("sim_keys", 3, SIM_KEYS)):
        req = TrainRequest(
            [str(data)],
            "no_hierarchy",
            16,
            d / f"ck_{name}",
            split=4,
            config="tiny",
            steps=steps,
            obs_keys=keys,
            language="learned",
            show_progress=False,
            seed=1,
        )
        out[name] = d / f"b_{name}"
        export_bundle(train(req).checkpoint, out[name], int8=name == "trained")
    return out


def test_wilson_interval_matches_known_values():
    for (k, n), (lo, hi) in {
        (0, 10): (0.0, 0.2775),
        (5, 10): (0.2366, 0.7634),
        (10, 10): (0.7225, 1.0),
        (45, 50): (0.7864, 0.9565),
    }.items():
        got = wilson_interval(k, n)
        assert got[0] == pytest.approx(lo, abs=1e-4) and got[1] == pytest.approx(hi, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_success_rate_measures_the_policy_and_horizon_sets_the_replanning(bundles):
    good = evaluate(bundles["trained"], "point_reach", episodes=12, seed=500, horizon=4)
    # barely trained and blind to the target: the harness must not report success for it
    bad = evaluate(bundles["sim_keys"], "point_reach", episodes=12, seed=500, horizon=4)
    assert good.success_rate >= 0.75 > bad.success_rate
    assert good.ci95[0] <= good.success_rate <= good.ci95[1]
    for ep in good.per_episode:
        assert ep.queries == math.ceil(ep.steps / 4)
    # the int8 graph's closed-loop success is measured, not assumed: on the same 12 seeds it
    # keeps the fp32 graph's success (one episode's slack) and precision, and it is not fp32
    q = evaluate(bundles["trained"], "point_reach", episodes=12, seed=500, horizon=4, graph="fused_int8")
    assert q.graph == "fused_int8" and q.successes >= good.successes - 1 and q.success_rate >= 0.75
    assert q.mean_precision_error <= 1.25 * good.mean_precision_error
    assert [e.precision_error for e in q.per_episode] != [e.precision_error for e in good.per_episode]


def test_cli_json_and_video(bundles, tmp_path, capsys):
    png, mp4 = tmp_path / "strip.png", tmp_path / "ep.mp4"
    argv = [
        "--bundle",
        str(bundles["trained"]),
        "--task",
        "point_reach",
        "--episodes",
        "3",
        "--quiet",
        "--json",
    ]
    assert main([*argv, "--video", str(png)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"task", "episodes", "success_rate", "ci95"} <= set(summary) and summary["episodes"] == 3
    assert cv2.imread(str(png)).shape[0] == 96  # the default sim image size
    assert main([*argv, "--video", str(mp4)]) == 0
    cap = cv2.VideoCapture(str(mp4))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) > 5
    import av

    with av.open(str(mp4)) as container:  # what browsers play: H.264 in yuv420p
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
    rrd = tmp_path / "eval.rrd"
    assert main([*argv, "--rerun", str(rrd)]) == 0
    assert rrd.stat().st_size > 1000  # chunks, actions and frames of 3 episodes
    assert main([*argv, "--horizon", "99"]) == 1
    assert "--horizon must be in [1, chunk=16]" in capsys.readouterr().err


def test_cli_runs_in_the_mujoco_sim(bundles, capsys):
    pytest.importorskip("csp_sim.env", reason="the MuJoCo sim is not installed")
    argv = ["--bundle", str(bundles["sim_keys"]), "--task", "reach", "--episodes", "2", "--horizon", "8"]
    assert main([*argv, "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # three training steps, and blind to the marker: it must not reach it within 1 cm, so every
    # episode runs the task's 100 steps, replanning every 8 (13 queries)
    assert summary["task"] == "reach" and summary["episodes"] == 2
    assert summary["success_rate"] == 0.0 and summary["ci95"] == pytest.approx(wilson_interval(0, 2))
    assert summary["mean_steps"] == 100 and summary["mean_precision_error"] > 0.01
    assert [(e["steps"], e["queries"]) for e in summary["per_episode"]] == [(100, 13), (100, 13)]


SPELLINGS = [
    "reach the red target and close the gripper",
    "  Reach the RED target and close the gripper. ",
    "reach the red target",
    "fly",
]


def test_eval_and_the_server_accept_and_refuse_the_same_instruction_spellings(bundles, capsys):
    """csp-eval --instruction runs a spelling exactly as csp-server would take it."""
    from csp_server.engine import EngineConfig, PolicyEngine
    from csp_server.errors import ServeError

    engine = PolicyEngine(bundles["trained"], EngineConfig(warmup_iters=1))
    argv = ["--bundle", str(bundles["trained"]), "--task", "point_reach", "--episodes", "1", "--quiet"]
    for text in SPELLINGS:
        try:
            engine.sessions.touch("robot", text, 0)
            server_ok = True
        except ServeError as exc:
            assert exc.code == "INVALID_ARGUMENT" and exc.field == "instruction"
            server_ok = False
        code = main([*argv, "--json", "--instruction", text])
        out, err = capsys.readouterr()
        assert code == (0 if server_ok else 1), (text, err)
        if server_ok:
            assert json.loads(out.strip().splitlines()[-1])["instruction"] == text
        else:
            assert err.strip().splitlines()[-1].startswith("error: unknown instruction")
    assert [t for t in SPELLINGS if engine.sessions.language.normalize(t) == SPELLINGS[0]] == SPELLINGS[:2]


def test_eval_runs_any_instruction_on_a_free_text_bundle(bundles, tmp_path, capsys):
    """With a sentence encoder in the bundle, csp-eval --instruction takes unseen text."""
    import shutil

    from support.text_encoders import build_text_encoder

    free = tmp_path / "free"
    shutil.copytree(bundles["trained"], free)
    manifest = json.loads((free / "manifest.json").read_text())
    build_text_encoder(free / "language", manifest["language"]["dim"], ["reach", "red", "target"])
    manifest["language"].update(
        free_text=True,
        encoder_file="language/encoder.onnx",
        tokenizer_file="language/tokenizer.json",
        max_tokens=16,
    )
    (free / "manifest.json").write_text(json.dumps(manifest))
    text = "fly to the red thing"
    for bundle, code in ((free, 0), (bundles["trained"], 1)):
        argv = ["--bundle", str(bundle), "--task", "point_reach", "--episodes", "1", "--quiet"]
        assert main([*argv, "--json", "--instruction", text]) == code
        out, err = capsys.readouterr()
        if code == 0:
            assert json.loads(out.strip().splitlines()[-1])["instruction"] == text
        else:
            assert err.strip().splitlines()[-1].startswith("error: unknown instruction")


def _raises(exc):
    def write(*args, **kwargs):
        raise exc

    return write


@pytest.mark.parametrize("where", ["read-only", "missing-parent", "full-disk"])
def test_a_video_that_cannot_be_written_keeps_the_evaluation(bundles, tmp_path, capsys, monkeypatch, where):
    """--video is optional: a read-only file system, a path under a file, or a full disk warns
    once, and the exit code and the --json summary are those of the evaluation itself."""
    from csp_core.formats import video as video_format

    target = tmp_path / "ep.mp4"
    if where == "read-only":  # the encoder's open fails as on a read-only mount (root ignores chmod)
        monkeypatch.setattr(video_format, "write_video", _raises(OSError(30, "Read-only file system")))
    elif where == "missing-parent":
        (tmp_path / "afile").write_text("x")
        target = tmp_path / "afile" / "ep.mp4"  # a parent that is a file: mkdir fails for real
    else:
        full = video_format.VideoError(f"{target}: encoding failed (No space left on device)")
        monkeypatch.setattr(video_format, "write_video", _raises(full))
    argv = ["--bundle", str(bundles["trained"]), "--task", "point_reach", "--episodes", "3", "--quiet"]
    assert main([*argv, "--json", "--video", str(target)]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["episodes"] == 3 and summary["video"] is None
    assert summary["video_error"].startswith(f"--video {target}: not written")
    assert err.count("warning: --video") == 1 and "error:" not in err
    assert not target.exists()
