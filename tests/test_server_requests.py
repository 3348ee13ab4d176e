"""The batcher's request record: when a request is dead, and settling futures a client left."""

import asyncio

import numpy as np

from csp_server.requests import ChunkResult, InferRequest, set_exception, set_result


def _chunk():
    return ChunkResult(None, np.zeros((2, 7)), None, None, 0.0, 0.0, 0.0, 1)


def test_a_request_is_dead_when_its_client_cancelled_or_its_deadline_passed():
    loop = asyncio.new_event_loop()
    try:
        live = InferRequest({}, np.zeros(1), deadline=10.0, final=loop.create_future())
        assert live.dead(10.0) is None  # at the deadline itself: still served
        assert live.dead(10.5) == "deadline"
        gone = InferRequest({}, np.zeros(1), final=loop.create_future())
        gone.final.cancel()  # the client went away
        assert gone.dead(0.0) == "cancelled"
    finally:
        loop.close()


def test_settling_a_future_the_client_already_cancelled_is_a_no_op():
    loop = asyncio.new_event_loop()
    try:
        fut = loop.create_future()
        fut.cancel()
        set_result(fut, _chunk())  # no InvalidStateError in the batcher
        set_exception(fut, RuntimeError("late"))
        set_result(None, _chunk())
        open_fut = loop.create_future()
        set_exception(open_fut, RuntimeError("refused"))
        set_result(open_fut, _chunk())  # the first outcome stays
        assert isinstance(open_fut.exception(), RuntimeError)
    finally:
        loop.close()
