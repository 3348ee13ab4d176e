"""--openpi-aliases: openpi clients that send LIBERO/DROID keys are served through a declared
table; the table is checked against the bundle; unknown keys and doubled keys are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import FixtureConfig, ServerThread, build_bundle, sample_inputs

from csp_core.bundle import read_manifest
from csp_core.cli import CliError, UsageError
from csp_server.config import ServerConfig
from csp_server.errors import ServeError
from csp_server.openpi_aliases import MAX_ALIASES, apply_aliases, check_aliases
from csp_server.openpi_transport import pack, unpack

websockets_sync = pytest.importorskip("websockets.sync.client")

KEYS = ["agentview_image", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
LIBERO = {
    "observation/image": "agentview_image",
    "observation/state": "robot0_eef_pos",
    "observation/quat": "robot0_eef_quat",
    "observation/gripper": "robot0_gripper_qpos",
    "task": "prompt",
}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"agentview_image": (32, 32)}, hidden=16))
    return d


@pytest.fixture(scope="module")
def server(bundle, tmp_path_factory):
    table = tmp_path_factory.mktemp("aliases") / "libero.json"
    table.write_text(json.dumps(LIBERO))
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="off", http="off", openpi="127.0.0.1:0", no_zenoh=True,
        openpi_aliases=str(table), warmup_iters=1, global_threadpool=False,
    )  # fmt: skip
    with ServerThread(cfg) as srv:
        yield srv


def libero_request(bundle, **extra):
    state, images = sample_inputs(read_manifest(bundle))
    obs = {**state, **images}
    back = {v: k for k, v in LIBERO.items()}
    return {**{back[k]: v for k, v in obs.items()}, "task": "press the G key", **extra}


def ask(server, frame):
    with websockets_sync.connect(server.endpoints["openpi"], compression=None) as ws:
        meta = unpack(ws.recv())
        ws.send(pack(frame))
        return meta, ws.recv()


def test_a_libero_style_client_is_served_through_the_table(server, bundle):
    meta, reply = ask(server, libero_request(bundle))
    assert meta["observation_aliases"] == LIBERO
    out = unpack(reply)
    assert out["actions"].shape == (16, 7)


def test_keys_outside_the_table_and_the_bundle_are_still_refused_by_name(server, bundle):
    _, reply = ask(
        server, libero_request(bundle, **{"observation/wrist_image": np.zeros((8, 8, 3), np.uint8)})
    )
    assert reply.startswith("error: INVALID_ARGUMENT: obs.observation/wrist_image: unknown key")


def test_an_alias_and_its_target_together_are_refused_naming_both(server, bundle):
    state, _ = sample_inputs(read_manifest(bundle))
    _, reply = ask(server, libero_request(bundle, robot0_eef_pos=state["robot0_eef_pos"]))
    assert reply.startswith("error: INVALID_ARGUMENT: obs.robot0_eef_pos: given twice")
    assert "'observation/state'" in reply and "'robot0_eef_pos'" in reply


@pytest.mark.parametrize(
    ("table", "pattern"),
    [
        ({"a": "robot0_eef_pos", "b": "robot0_eef_pos"}, r"'a' and 'b' both map onto 'robot0_eef_pos'"),
        ({"x": "prompt", "y": "prompt"}, r"both map onto 'prompt'"),
        ({"observation/image": "no_such_key"}, r"not an observation key of the bundle"),
        ({"robot0_eef_quat": "robot0_eef_pos"}, r"'robot0_eef_quat' is itself a bundle key"),
        ({"prompt": "robot0_eef_pos"}, r"'prompt' is itself a bundle key"),
        ({"a": 3}, r"'a' must map to a bundle key"),
        ({"a": ""}, r"'a' must map to a bundle key"),
        (["observation/image"], r"must be a JSON object"),
        ({f"k{i}": "prompt" for i in range(MAX_ALIASES + 1)}, rf"at most {MAX_ALIASES}"),
    ],
)
def test_a_table_that_could_map_a_key_twice_or_nowhere_is_refused(table, pattern):
    with pytest.raises(UsageError, match=pattern):
        check_aliases(table, KEYS, "--openpi-aliases t.json")


def test_apply_aliases_renames_and_refuses_doubles():
    assert apply_aliases({"a": 1, "q": 2, 7: 3}, {"a": "x"}) == {"x": 1, "q": 2, 7: 3}
    with pytest.raises(ServeError, match="given twice, as 'a' and 'x'") as err:
        apply_aliases({"a": 1, "x": 2}, {"a": "x"})
    assert err.value.field == "obs.x"
    with pytest.raises(ServeError, match="given twice"):
        apply_aliases({"x": 2, "a": 1}, {"a": "x"})  # either order


def test_a_bad_table_stops_the_server_before_it_serves(bundle, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"observation/image": "nope"}))
    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="off", http="off", openpi="127.0.0.1:0", no_zenoh=True,
        openpi_aliases=str(bad), warmup_iters=1,
    )  # fmt: skip
    with pytest.raises(CliError, match=r"--openpi-aliases .*bad\.json: 'observation/image' -> 'nope'"):
        ServerThread(cfg).__enter__()
    bad.write_text("{not json")
    with pytest.raises(CliError, match=r"--openpi-aliases .*: invalid JSON"), ServerThread(cfg):
        pass
    with pytest.raises(UsageError, match=r"--openpi-aliases .*none\.json: no such file"):
        ServerConfig.of(bundle=str(bundle), openpi_aliases=str(tmp_path / "none.json"))
