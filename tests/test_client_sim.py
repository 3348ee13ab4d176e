"""The sim robot: closed loop through the client, exact replay of a recording, video.

Skipped cleanly when the simulator (mujoco, csp_sim) is not importable.
"""

import numpy as np
import pytest

sim_env = pytest.importorskip("csp_sim.env", reason="the sim (csp_sim + mujoco) is not available")

from support.sim import oracle_mailbox, require_offscreen_gl  # noqa: E402

from csp_client.loop import ControlLoop, LoopConfig  # noqa: E402
from csp_client.policies import fake_spec  # noqa: E402
from csp_client.recorder import EpisodeRecorder, RolloutWriter  # noqa: E402
from csp_client.robots.sim import SimRobot  # noqa: E402
from csp_client.transports.inprocess import InProcessLink  # noqa: E402
from csp_core.dataset import DatasetFile  # noqa: E402


def test_sim_reach_succeeds_records_and_replays_exactly(tmp_path):
    tr, spec = oracle_mailbox("reach")
    spec = tr.connect(5.0)
    rec = EpisodeRecorder(spec.action_dim, spec.chunk)
    with SimRobot("reach", control_hz=spec.control_hz, expose_state=True) as robot, tr:
        loop = ControlLoop(robot, tr, spec, LoopConfig(), recorder=rec)
        res = loop.run_episode(3)
    assert res.success and res.starvation_ticks == 0 and res.steps < 100
    out = tmp_path / "reach_rollouts.hdf5"
    with RolloutWriter(out, env_args={"env_name": "reach", "control_hz": 20.0}, instruction="reach") as w:
        w.add_rollout(res.record)
        w.commit()
    with DatasetFile(out) as ds:
        demo = ds.load("demo_0", require_states=True)
    assert "_sim_state" not in demo.obs
    env = sim_env.PandaEnv("reach", control_hz=20.0)
    env.reset(3)
    env.set_state(demo.states[0])
    for t, a in enumerate(demo.actions):
        if t:
            np.testing.assert_array_equal(env.get_state(), demo.states[t])
        _, _, done, info = env.step(a)
    assert info["success"] and done
    env.close()


def test_sim_video_is_browser_playable_h264(tmp_path):
    """The episode video goes through csp_core.formats.video (H.264, yuv420p), not OpenCV's mp4v."""
    from csp_core.formats.video import probe_video, read_video

    tr, spec = oracle_mailbox("reach")
    spec = tr.connect(5.0)
    video = tmp_path / "ep_{episode}.mp4"
    require_offscreen_gl()  # only a missing GL skips; any error of the test itself fails it
    robot = SimRobot("reach", control_hz=20.0, expose_state=True, video=video, video_size=64)
    with robot, tr:
        ControlLoop(robot, tr, spec, LoopConfig(max_steps=20)).run_episode(0)
    path = tmp_path / "ep_0.mp4"
    assert robot.video_paths == [path] and path.exists()
    assert not list(tmp_path.glob(".*tmp*"))  # written under a temporary name, renamed at the end
    info = probe_video(path)
    assert info["video.codec"] == "h264" and info["video.pix_fmt"] == "yuv420p"
    assert (info["video.height"], info["video.width"], info["video.fps"]) == (64, 64, 20)
    frames = read_video(path)
    assert len(frames) == 21  # the reset frame, then one per step
    assert frames.shape[1:] == (64, 64, 3) and frames.std() > 1.0  # a picture, not a blank


def _image_link(size=64):
    import dataclasses
    import threading

    from csp_client.messages import ObservationField
    from csp_client.policies import GoalPolicy
    from csp_client.transports.wire import encode_request

    probe = sim_env.PandaEnv("reach", control_hz=20.0)
    obj = int(probe.reset(0)["object"].shape[0])
    probe.close()
    base = fake_spec(16, 20.0, object_dim=obj)
    spec = dataclasses.replace(
        base, observation=(*base.observation, ObservationField("agentview_image", (size, size, 3), "uint8"))
    )

    class Wire(InProcessLink):
        def __init__(self, *a):
            super().__init__(*a)
            self.sent = []

        def send(self, request):
            self.sent.append((request, encode_request(request, spec, "sim"), threading.current_thread().name))
            super().send(request)

    return Wire(GoalPolicy(spec), spec)


def test_sim_cameras_are_sources_behind_the_camera_interface_without_flags(tmp_path):
    """``--robot sim`` needs no --camera: the renderer feeds the policy's image keys through the
    same rig, resize and encoder as a real camera; a --camera flag replaces one."""
    from csp_client.runner import ClientOptions, run_client
    from csp_protos.codec import encode_image

    link = _image_link()
    opts = ClientOptions(robot="sim", task="reach", server="fake://")
    opts.loop.max_steps = 30
    require_offscreen_gl()
    out = run_client(opts, link=link)
    s = out.summary.as_dict()
    assert s["cameras"]["agentview_image"]["source"] == "sim:agentview_image"
    assert s["cameras"]["agentview_image"]["frames"] >= 30 and s["stale_ticks"] == 0
    assert s["images"]["requests"] == len(link.sent) >= 2 and s["images"]["encoded_on"] == "control thread"
    for req, msg, _ in link.sent:
        img = msg.images["agentview_image"]
        assert (img.height, img.width) == (64, 64) and req.obs["agentview_image"].shape == (64, 64, 3)
        assert img.data == encode_image(req.obs["agentview_image"], "jpeg", 90).data

    import cv2

    clip = tmp_path / "c.mp4"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (96, 80))
    for _ in range(5):
        vw.write(np.full((80, 96, 3), (30, 200, 10), np.uint8))  # BGR: red 10, green 200
    vw.release()
    link = _image_link()
    opts = ClientOptions(robot="sim", task="reach", server="fake://", camera=[f"agentview_image=file:{clip}"])
    opts.loop.max_steps = 20
    out = run_client(opts, link=link)
    assert out.summary.as_dict()["cameras"]["agentview_image"]["source"] == f"file:{clip}"
    for req, _, _ in link.sent:
        frame = req.obs["agentview_image"]
        assert frame.shape == (64, 64, 3) and abs(int(np.median(frame[..., 1])) - 200) < 8
