"""The real-arm path with cameras, end to end, without hardware, against a live csp-server.

``csp-client --robot panda --panda-backend fake --camera KEY=file:clip.mp4 ...`` (issue 9
section 4): the fake arm supplies the proprioception, video files played in a loop stand in
for the two webcams, and a synthetic bundle with two camera inputs (64 and 48 px) is served
on gRPC, Zenoh and openpi's WebSocket at once. Checked: the run, its camera and image
figures, the recorded frames (each from its own camera, at the bundle's size), a LeRobot
recording over Zenoh, the camera flags against the policy's image keys, and that identical
frames give identical actions on every transport.
"""

from __future__ import annotations

import json
import time

import cv2
import h5py
import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
pytest.importorskip("grpc")

from support import FixtureConfig, ServerThread, build_bundle, free_port

from csp_client.cli import main
from csp_client.mailbox import Mailbox
from csp_client.transports.grpc_link import GrpcLink
from csp_protos.codec import decode_image, encode_image

cv2.setNumThreads(1)

SIZES = {"agentview_image": (64, 64), "robot0_eye_in_hand_image": (48, 48)}
GREEN = {"agentview_image": 40, "robot0_eye_in_hand_image": 220}
INSTRUCTION = "press the C key"  # the fixture's first instruction: what the loop picks
STATE = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")  # the fixture's state keys

# openpi-client calls websockets' connect() outside a context manager; websockets 17 warns.
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect.. must be used as a context manager:DeprecationWarning"
)


def write_clip(path, green, frames=12, size=(240, 320), fps=30.0):
    """A webcam-sized clip: red moves with the frame, green says which camera, blue is 30."""
    h, w = size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(frames):
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[..., 0] = ((xx + 20 * i) % 200 + 20).astype(np.uint8)
        rgb[..., 1] = green
        rgb[..., 2] = 30
        rgb[yy < 10] = 0  # a band, so a picture is not a flat colour
        vw.write(np.ascontiguousarray(rgb[:, :, ::-1]))
    vw.release()
    return path


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    d = tmp_path_factory.mktemp("clips")
    return {k: write_clip(d / f"{k}.mp4", GREEN[k]) for k in SIZES}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from csp_server.config import ServerConfig

    bundle = tmp_path_factory.mktemp("vision_bundle")
    build_bundle(bundle, FixtureConfig(hidden=16, images=SIZES))
    zport = free_port()
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="127.0.0.1:0", http="off", openpi="127.0.0.1:0",
        zenoh_listen=[f"tcp/127.0.0.1:{zport}"], warmup_iters=1, global_threadpool=False, grace_s=0.5,
    )  # fmt: skip
    with ServerThread(cfg) as srv:
        srv.zenoh = f"tcp/127.0.0.1:{zport}"
        yield srv


def panda_argv(server_url, clips, *extra):
    argv = ["--robot", "panda", "--panda-backend", "fake", "--server", server_url, "--max-steps", "50"]
    for key, path in clips.items():
        argv += ["--camera", f"{key}=file:{path}"]
    return [*argv, "--json", *extra]


def summary_of(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def chunks_with_their_observations(path):
    """Every FINAL chunk of the recorded episode with the exact observation it answered."""
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        obs = {k: g["obs"][k][()] for k in g["obs"]}
        c = g["client"]
        acts, start, stage = c["chunk_actions"][()], c["chunk_start_tick"][()], c["chunk_stage"][()]
    return [
        (int(s), {k: v[s] for k, v in obs.items()}, a)
        for a, s, st in zip(acts, start, stage, strict=True)
        if st == 2
    ]


def ask(link, obs, tick):
    """One request through the client's own mailbox and link, images encoded as the loop does."""
    images = {k: encode_image(obs[k], "jpeg", 90) for k in SIZES}
    with Mailbox(link) as mb:
        mb.connect(30.0)
        mb.request(obs, tick, instruction=INSTRUCTION, images=images)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            reply = mb.poll()
            if reply is not None and getattr(reply, "stage", 2) == 2:
                assert hasattr(reply, "actions"), reply
                return np.asarray(reply.actions)
            time.sleep(0.005)
    raise AssertionError("no reply")


def test_the_real_arm_path_with_file_cameras_over_grpc_and_identical_actions_everywhere(
    server, clips, tmp_path, capsys
):
    record = tmp_path / "rollouts.hdf5"
    assert main(panda_argv(server.endpoints["grpc"], clips, "--record", str(record))) == 0
    s = summary_of(capsys)
    assert s["episodes"] == 1 and s["episode_errors"] == 0 and s["steps"] == 50 and s["chunks"] >= 2
    assert s["camera_error_ticks"] == 0 and s["stale_ticks"] == 0
    for key, path in clips.items():
        cam = s["cameras"][key]
        assert cam["source"] == f"file:{path}" and cam["frames"] >= 30 and cam["errors"] == 0
        assert cam["state"] == "ok" and cam["last_error"] is None  # as the run left it
    img = s["images"]
    assert img["requests"] == s["requests"] and img["encoded_on"] == "control thread"
    raw = sum(h * w * 3 for h, w in SIZES.values())
    assert 500 < img["bytes_per_request_mean"] < raw  # JPEG at the bundle's size, not a webcam frame
    assert set(img["bytes_per_request_by_key"]) == set(SIZES)

    # The recorded frames are the bundle's size, each from its own camera.
    with h5py.File(record, "r") as f:
        for key, (h, w) in SIZES.items():
            frames = f["data/demo_0/obs"][key][()]
            assert frames.shape == (50, h, w, 3)
            assert np.abs(np.median(frames[..., 1], axis=(1, 2)) - GREEN[key]).max() < 8, key
            assert np.abs(np.median(frames[:, -5:, :, 2]) - 30) < 8 and frames[:, :2].max() < 40  # the band
        assert f["data/demo_0/obs/robot0_eef_pos"].shape == (50, 3)

    # Identical frames give identical actions: every chunk of the run, asked again with the very
    # observation it answered, over gRPC and Zenoh through the client's links, and over openpi's
    # WebSocket with the pixels the server decodes from those JPEGs.
    pairs = chunks_with_their_observations(record)
    assert len(pairs) >= 2
    zenoh_ok = True
    try:
        from csp_client.transports.zenoh_link import ZenohLink
    except ImportError:
        zenoh_ok = False
    openpi = pytest.importorskip("openpi_client.websocket_client_policy")
    host, port = server.endpoints["openpi"].removeprefix("ws://").rsplit(":", 1)
    policy = openpi.WebsocketClientPolicy(host, int(port))
    try:
        for tick, obs, actions in pairs[:3]:
            grpc_again = ask(
                GrpcLink(server.endpoints["grpc"].removeprefix("grpc://"), session_id="again"), obs, tick
            )
            np.testing.assert_array_equal(grpc_again, actions)
            if zenoh_ok:
                zen = ask(ZenohLink(server.zenoh, robot_id="zen"), obs, tick)
                np.testing.assert_array_equal(zen, actions)
            pixels = {
                k: decode_image(encode_image(obs[k], "jpeg", 90), f"images.{k}", (*SIZES[k], 3))
                for k in SIZES
            }
            state = {k: np.asarray(obs[k], np.float32) for k in STATE}  # what the client sent (float32)
            out = policy.infer({**state, **pixels, "prompt": INSTRUCTION})
            np.testing.assert_array_equal(np.asarray(out["actions"], np.float32), actions)
    finally:
        policy._ws.close()


def test_over_zenoh_recorded_as_lerobot(server, clips, tmp_path, capsys):
    pytest.importorskip("zenoh")
    from csp_core.formats.convert import open_dataset

    out = tmp_path / "lerobot"
    url = f"zenoh://{server.zenoh}"
    assert (
        main(panda_argv(url, clips, "--record", str(out), "--format", "lerobot", "--jpeg-quality", "70")) == 0
    )
    s = summary_of(capsys)
    assert s["episode_errors"] == 0 and s["chunks"] >= 2 and s["images"]["jpeg_quality"] == 70
    with open_dataset(out) as ds:
        (demo,) = list(ds)
        assert len(demo) == 50 and demo.actions.shape == (50, 7)
        for key, (h, w) in SIZES.items():
            frames = demo.obs[key]
            assert frames.shape == (50, h, w, 3)  # H.264 video, within codec loss
            assert np.abs(np.median(frames[..., 1], axis=(1, 2)) - GREEN[key]).max() < 12, key


def test_the_camera_flags_must_cover_exactly_the_policys_image_keys(server, clips, capsys):
    url = server.endpoints["grpc"]
    base = ["--robot", "panda", "--panda-backend", "fake", "--server", url, "--max-steps", "5"]
    assert main(base) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: the policy needs camera images")
    assert "--camera agentview_image=SOURCE --camera robot0_eye_in_hand_image=SOURCE" in err
    one = ["--camera", f"agentview_image=file:{clips['agentview_image']}"]
    wrong = ["--camera", f"wrist_image=file:{clips['agentview_image']}"]
    assert main([*base, *one, *wrong]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "['robot0_eye_in_hand_image']" in err and "wrist_image=file:" in err
    assert "not an image input of the policy" in err
    gone = [
        "--camera",
        "agentview_image=file:/nonexistent/a.mp4",
        "--camera",
        f"robot0_eye_in_hand_image=file:{clips['agentview_image']}",
    ]
    assert main([*base, *gone]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: cameras not ready: agentview_image=file:/nonexistent/a.mp4")
