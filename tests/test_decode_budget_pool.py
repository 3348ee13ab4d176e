"""The decode pool's per-robot share, and decoding that never runs on the event loop.

Ordering is asserted with events, never with wall-clock times: a job that "takes forever"
(the 50 s inflate bomb of issue 23) is a worker blocked on an event the test holds.
"""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import httpx
import pytest
from support import FixtureConfig, ServerThread, build_bundle, loopback_config, sample_inputs

from csp_core.bundle import read_manifest
from csp_protos.codec import CodecError, decode_chunk, make_observation
from csp_protos.v1 import policy_pb2_grpc as pb_grpc
from csp_server.decode_pool import DecodePool
from csp_server.errors import ServeError

BOUND_S = 20.0  # how long a test waits for something that must happen (a bound, not a figure)


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, BOUND_S))


async def _until(cond) -> None:
    while not cond():
        await asyncio.sleep(0.001)


# ------------------------------------------------------------------ the pool alone
def test_a_robot_past_its_share_is_refused_and_another_robot_is_served_meanwhile():
    gate = threading.Event()

    async def main():
        pool = DecodePool(2, per_robot=3)
        bombs = [asyncio.create_task(pool.run("bomber", gate.wait)) for _ in range(3)]
        await _until(lambda: pool.held_by("bomber") == 3)
        with pytest.raises(ServeError) as info:
            await pool.run("bomber", gate.wait)
        assert info.value.code == "RESOURCE_EXHAUSTED" and "at most 3" in str(info.value)
        # the bomber holds one worker (all but one), its others wait: the robot gets the other
        assert await pool.run("robot", lambda: "frame") == "frame"
        assert not any(b.done() for b in bombs) and pool.held_by("bomber") == 3
        gate.set()
        assert await asyncio.gather(*bombs) == [True] * 3
        assert pool.held == 0
        pool.close()

    _run(main())


def test_free_workers_take_the_waiting_robots_in_turn():
    gate = threading.Event()
    order: list[str] = []

    def job(name: str, wait: bool = False) -> None:
        if wait:
            gate.wait()
        order.append(name)

    async def main():
        pool = DecodePool(1, per_robot=8)
        first = asyncio.create_task(pool.run("a", job, "a1", True))
        await _until(lambda: pool._running == 1)
        rest = [asyncio.create_task(pool.run("a", job, f"a{i}")) for i in (2, 3, 4)]
        await asyncio.sleep(0)
        rest.append(asyncio.create_task(pool.run("b", job, "b1")))
        await _until(lambda: pool.held == 5)
        gate.set()
        await asyncio.gather(first, *rest)
        pool.close()

    _run(main())
    # b joined the ring behind a (which had a2 waiting already), then the two alternate
    assert order == ["a1", "a2", "b1", "a3", "a4"]


def test_a_cancelled_job_frees_its_share_only_once_its_worker_is_done():
    gate = threading.Event()
    ran: list[str] = []

    def job(name: str) -> None:
        gate.wait()
        ran.append(name)

    async def main():
        pool = DecodePool(1, per_robot=2)
        running = asyncio.create_task(pool.run("a", job, "running"))
        await _until(lambda: pool._running == 1)
        queued = asyncio.create_task(pool.run("a", job, "queued"))
        await _until(lambda: pool.held_by("a") == 2)
        queued.cancel()
        await asyncio.gather(queued, return_exceptions=True)
        assert pool.held_by("a") == 1  # the queued one is gone
        running.cancel()
        await asyncio.gather(running, return_exceptions=True)
        assert pool.held_by("a") == 1  # its thread is still busy: the share is still taken
        with pytest.raises(ServeError):  # and the pool is still full for this robot's next-but-one
            await asyncio.gather(pool.run("a", job, "x"), pool.run("a", job, "y"))
        gate.set()
        await _until(lambda: pool.held == 0)
        pool.close()

    _run(main())
    assert "queued" not in ran and "running" in ran


def test_the_whole_backlog_is_bounded_and_errors_come_back():
    async def main():
        pool = DecodePool(2, max_pending=0)
        with pytest.raises(ServeError, match="waiting to be decoded or embedded"):
            await pool.run("a", lambda: None)
        pool.max_pending = 4

        def bad() -> None:
            raise CodecError("images.cam", "not a decodable PNG image")

        with pytest.raises(CodecError, match=r"images\.cam"):
            await pool.run("a", bad)
        assert pool.held == 0
        pool.close()

    _run(main())


# ------------------------------------------------------------------ through a server
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("bundle")
    build_bundle(d, FixtureConfig(images={"cam": (24, 24)}, hidden=32))
    return d


@pytest.fixture(scope="module")
def server(bundle):
    with ServerThread(loopback_config(bundle, grace_s=5)) as srv:
        yield srv


def _obs(bundle, encoding: str = "jpeg", **kw):
    state, images = sample_inputs(read_manifest(bundle))
    return make_observation(state, images, instruction="press the C key", image_encoding=encoding, **kw)


def test_even_a_tiny_frame_is_decoded_off_the_event_loop(server, bundle, monkeypatch):
    service = server.app.service
    threads: list[str] = []
    decode = service.schema.decode

    def spy(msg, limits):
        threads.append(threading.current_thread().name)
        return decode(msg, limits)

    monkeypatch.setattr(service.schema, "decode", spy)
    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    try:
        stub = pb_grpc.PolicyServiceStub(channel)
        for encoding in ("jpeg", "png"):
            assert decode_chunk(
                stub.Infer(_obs(bundle, encoding, session_id="tiny"), timeout=10)
            ).actions.size
    finally:
        channel.close()
    assert len(threads) == 2 and all(t.startswith("csp-decode") for t in threads), threads


def test_one_robots_bombs_do_not_delay_another_robots_frames(server, bundle, monkeypatch):
    """The bomber's frames each hold a worker "forever" (a gate the test keeps shut): its
    share fills, its next frame is refused RESOURCE_EXHAUSTED, and a camera robot's genuine
    frame is answered while all of the bomber's are still pending."""
    service = server.app.service
    gate = threading.Event()
    work = service._decode_and_embed

    def slow_for_the_bomber(msg, images, text):
        if msg.session_id == "bomber":
            gate.wait(BOUND_S)
        return work(msg, images, text)

    monkeypatch.setattr(service, "_decode_and_embed", slow_for_the_bomber)
    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    other = grpc.insecure_channel(
        server.endpoints["grpc"].removeprefix("grpc://"), options=[("grpc.use_local_subchannel_pool", 1)]
    )
    try:
        stub = pb_grpc.PolicyServiceStub(channel)
        share = service.pool.per_robot
        bombs = [
            stub.Infer.future(_obs(bundle, "png", session_id="bomber"), timeout=BOUND_S) for _ in range(share)
        ]
        deadline = time.monotonic() + BOUND_S
        while service.pool.held_by("bomber") < share and time.monotonic() < deadline:
            time.sleep(0.005)
        assert service.pool.held_by("bomber") == share
        with pytest.raises(grpc.RpcError) as info:
            stub.Infer(_obs(bundle, "png", session_id="bomber"), timeout=BOUND_S)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        robot = pb_grpc.PolicyServiceStub(other)
        for tick in range(3):
            reply = robot.Infer(_obs(bundle, "png", session_id="camera-robot", tick=tick), timeout=BOUND_S)
            assert decode_chunk(reply).session_id == "camera-robot"
        assert not any(b.done() for b in bombs)
        gate.set()
        assert all(decode_chunk(b.result()).session_id == "bomber" for b in bombs)
    finally:
        gate.set()
        channel.close()
        other.close()


def test_a_real_inflate_bomb_is_refused_and_livez_answers(server, bundle):
    """The 1 GiB PNG of tests/test_decode_budget.py against the 24x24 camera, over gRPC."""
    from support.bombs import png, zero_stream

    bomb = _obs(bundle, "png", session_id="bomber")
    bomb.images["cam"].data = png(24, 24, zero_stream(1024 << 20))
    channel = grpc.insecure_channel(server.endpoints["grpc"].removeprefix("grpc://"))
    try:
        stub = pb_grpc.PolicyServiceStub(channel)
        futures = [stub.Infer.future(bomb, timeout=BOUND_S) for _ in range(4)]
        livez = httpx.get(f"{server.endpoints['http']}/livez", timeout=BOUND_S)
        assert livez.status_code == 200
        for f in futures:
            with pytest.raises(grpc.RpcError) as info:
                f.result()
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert info.value.details().startswith("images.cam: not a decodable PNG image (")
        assert decode_chunk(stub.Infer(_obs(bundle, "png", session_id="camera-robot"), timeout=BOUND_S))
    finally:
        channel.close()


# ------------------------------------------------------------------ openpi integer images
def test_openpi_integer_images_out_of_range_are_refused_not_wrapped(bundle):
    """int64 300 used to become pixel 44 and -1 pixel 255; now INVALID_ARGUMENT naming the
    field. In-range integers (what numpy clients send as int64) are still cast and served."""
    import numpy as np
    import websockets.sync.client

    from csp_server.openpi_transport import pack, unpack

    state, images = sample_inputs(read_manifest(bundle))
    with (
        ServerThread(loopback_config(bundle, grpc="off", http="off", openpi="127.0.0.1:0")) as srv,
        websockets.sync.client.connect(srv.endpoints["openpi"], compression=None) as ws,
    ):
        unpack(ws.recv())  # metadata
        base = {**{k: v.astype(np.float64) for k, v in state.items()}, "prompt": "press the C key"}
        for value, shown in ((300, "300"), (-1, "-1"), (1 << 40, str(1 << 40))):
            cam = images["cam"].astype(np.int64)
            cam[3, 4, 1] = value
            ws.send(pack({**base, "cam": cam}))
            reply = ws.recv()
            assert isinstance(reply, str) and reply.startswith(
                f"error: INVALID_ARGUMENT: obs.cam: value {shown} is out of range for uint8 (0..255)"
            ), reply
        ws.send(pack({**base, "cam": images["cam"].astype(np.int64)}))
        assert unpack(ws.recv())["actions"].shape == (16, 7)
        ws.send(pack({**base, "cam": images["cam"].astype(np.int16)}))
        assert unpack(ws.recv())["actions"].shape == (16, 7)
