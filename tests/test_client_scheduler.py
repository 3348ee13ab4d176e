"""Chunk scheduler: tick alignment, dropping, ordering, thresholds, retries, coarse-then-final."""

import math

import numpy as np
import pytest

from csp_client.merges import EnsembleMerge, ReplaceMerge, make_merge
from csp_client.messages import Chunk, ObservationField, PolicySpec, ReplyError, Stage, Ticket
from csp_client.scheduler import ChunkScheduler, LatencyTracker, Verdict

K, A = 8, 7


def spec(hz=20.0, split=2):
    return PolicySpec(
        chunk=K,
        control_hz=hz,
        action_dim=A,
        split=split,
        spectral_dims=tuple(range(6)),
        gripper_dims=(6,),
        observation=(ObservationField("robot0_eef_pos", (3,)),),
    )


def chunk(start, value=None, stage=Stage.FINAL, rid=0, latency=0.01, k=K):
    acts = (
        np.arange(k, dtype=np.float64)[:, None] + start + np.zeros((k, A))
        if value is None
        else np.full((k, A), value)
    )
    return Chunk(start, acts, stage, rid, ticket=Ticket(rid, start, 100.0), received_at=100.0 + latency)


def test_actions_are_aligned_by_tick_and_executed_ticks_dropped():
    s = ChunkScheduler(spec(), ReplaceMerge())
    assert s.action(0) is None and s.remaining(0) == 0
    assert s.on_reply(chunk(0), tick=0, now=0.0)
    assert s.action(0)[0] == 0 and s.action(7)[0] == 7 and s.action(8) is None
    # requested at tick 5, arrives when tick 8 is next: ticks 5..7 of it are dropped
    dropped = s.stats.dropped_ticks
    assert s.on_reply(chunk(5), tick=8, now=0.4)
    assert s.stats.dropped_ticks - dropped == 3
    assert s.action(8)[0] == 8 and s.action(12)[0] == 12 and s.action(13) is None
    assert s.remaining(8) == 5


def test_stale_out_of_order_and_invalid_chunks_are_refused():
    s = ChunkScheduler(spec(), ReplaceMerge())
    assert s.on_reply(chunk(4), tick=4, now=0.0) is Verdict.MERGED
    assert s.on_reply(chunk(2), tick=5, now=0.0) is Verdict.OUT_OF_ORDER  # older than the plan (reordered)
    assert s.stats.out_of_order == 1
    assert s.on_reply(chunk(5, k=K), tick=20, now=0.0) is Verdict.STALE  # entirely in the past
    assert s.stats.stale == 1
    bad = chunk(6)
    bad.actions[3, 2] = np.nan
    assert s.on_reply(bad, tick=6, now=0.0) is Verdict.INVALID
    wrong = Chunk(start_tick=7, actions=np.zeros((K, 5)))
    assert s.on_reply(wrong, tick=7, now=0.0) is Verdict.INVALID
    assert s.on_reply(chunk(30), tick=7, now=0.0) is Verdict.INVALID  # starts far in the future
    assert s.stats.invalid == 3
    assert s.action(6)[0] == 6  # the plan is untouched
    err = s.on_reply(
        ReplyError("INVALID_ARGUMENT", "bad obs", request_id=1, field="state.x"), tick=6, now=0.0
    )
    assert err is Verdict.ERROR and not err.rejected
    assert s.stats.errors == 1 and s.stats.last_error == "INVALID_ARGUMENT: bad obs (state.x)"
    assert s.stats.accepted == 1


def test_threshold_follows_the_measured_latency():
    s = ChunkScheduler(spec(hz=20.0), ReplaceMerge(), margin_ticks=1, initial_latency_s=0.05)
    assert s.threshold == 1 + 1 + 1  # ceil(0.05 * 20) + pickup tick + margin
    for _ in range(10):
        s.latency.add(0.1)
    assert s.threshold == 2 + 1 + 1
    for _ in range(40):
        s.latency.add(0.3)
    assert s.threshold == 6 + 1 + 1
    fixed = ChunkScheduler(spec(), ReplaceMerge(), threshold=5)
    fixed.latency.add(1.0)
    assert fixed.threshold == 5


def test_should_request_when_low_and_retry_a_lost_request():
    s = ChunkScheduler(spec(hz=20.0), ReplaceMerge(), threshold=3, retry_after_s=0.2)
    s.on_reply(chunk(0), tick=0, now=0.0)
    assert not s.should_request(tick=0, now=0.0)  # 8 left
    assert s.should_request(tick=5, now=0.25)  # 3 left
    s.on_request(Ticket(1, tick=5, sent_at=0.25))
    assert s.in_flight and not s.should_request(tick=6, now=0.3)
    assert s.should_request(tick=7, now=0.46)  # unanswered for > retry_after: presumed lost
    assert s.expire(0.46) == ()  # should_request already expired it, and counted it once
    s.on_request(Ticket(2, tick=7, sent_at=0.46))
    assert s.stats.retries == 1
    s.on_reply(chunk(7, rid=2), tick=8, now=0.5)
    assert not s.in_flight


def test_the_threshold_follows_the_latency_of_the_stage_executed_first():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_reply(chunk(0, latency=0.04), tick=0, now=0.0)
    s.on_reply(chunk(1, stage=Stage.COARSE, latency=0.02), tick=1, now=0.0)
    assert s.latency.count == 1 and s.latency.p90 == pytest.approx(0.04)
    c = ChunkScheduler(spec(), ReplaceMerge(), use_coarse=True)
    c.on_reply(chunk(0, latency=0.04), tick=0, now=0.0)
    c.on_reply(chunk(1, stage=Stage.COARSE, latency=0.02), tick=1, now=0.0)
    assert c.latency.count == 1 and c.latency.p90 == pytest.approx(0.02)
    t = LatencyTracker()
    t.add(math.nan)
    t.add(-1.0)
    assert t.count == 0


def test_coarse_is_ignored_unless_asked_for():
    s = ChunkScheduler(spec(), ReplaceMerge(), use_coarse=False)
    unused = s.on_reply(chunk(0, value=1.0, stage=Stage.COARSE, rid=1), tick=0, now=0.0)
    assert unused is Verdict.UNUSED and not unused.rejected
    assert s.action(0) is None


@pytest.mark.parametrize("merge", ["replace", "crossfade", "spectral", "ensemble"])
def test_final_refines_its_own_coarse_chunk(merge):
    """Coarse arrives first and is executed; its final chunk then takes over."""
    m = make_merge(merge, dims=range(6), split=2, chunk=K)
    s = ChunkScheduler(spec(), m, use_coarse=True)
    s.on_reply(chunk(0, value=0.0, rid=1), tick=0, now=0.0)
    for t in range(3):
        s.record_executed(t, s.action(t))
    assert s.on_reply(chunk(2, value=1.0, stage=Stage.COARSE, rid=2), tick=3, now=0.1)
    assert s.stats.accepted_coarse == 1
    s.record_executed(3, s.action(3))
    assert s.on_reply(chunk(2, value=2.0, stage=Stage.FINAL, rid=2), tick=4, now=0.2)
    assert not s.on_reply(chunk(2, value=3.0, stage=Stage.FINAL, rid=3), tick=4, now=0.2)  # same tick again
    last = s.action(9)[0]
    if merge == "ensemble":
        # the final chunk replaced the coarse one in the ensemble: tick 9 has only it
        assert last == pytest.approx(2.0)
    else:  # merged against the coarse plan being executed (crossfade ramps over the overlap)
        assert 1.8 <= last <= 2.0 + 1e-3


def test_ensemble_accumulates_across_chunks():
    s = ChunkScheduler(spec(), EnsembleMerge(m=0.0))
    s.on_reply(chunk(0, value=0.0), tick=0, now=0.0)
    s.on_reply(chunk(1, value=3.0), tick=1, now=0.0)
    s.on_reply(chunk(2, value=6.0), tick=2, now=0.0)
    assert s.action(2)[0] == pytest.approx(3.0)  # (0 + 3 + 6) / 3
    assert s.action(8)[0] == pytest.approx(4.5)  # (3 + 6) / 2
    assert s.action(9)[0] == pytest.approx(6.0)


def test_clear_forgets_the_plan_and_reset_the_episode():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_reply(chunk(0), tick=0, now=0.0)
    s.clear()
    assert s.action(1) is None
    s.on_reply(chunk(3), tick=3, now=0.0)
    s.reset()
    assert s.on_reply(chunk(0), tick=0, now=0.0)  # ticks start over in a new episode


def test_replies_to_a_previous_episode_are_stale():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_request(Ticket(7, tick=0, sent_at=0.0))
    s.on_reply(chunk(0, rid=7), tick=0, now=0.0)
    s.reset()
    s.on_request(Ticket(9, tick=0, sent_at=1.0))
    late = s.on_reply(chunk(40, rid=8), tick=2, now=1.1)  # late answer from the last episode
    assert late is Verdict.FOREIGN and late.rejected and not late
    assert s.stats.stale == 1
    assert not s.on_reply(chunk(40, rid=9), tick=2, now=1.1)  # tick far in the future
    assert s.on_reply(chunk(0, rid=9), tick=2, now=1.1)


def test_requests_overlap_when_the_latency_is_a_large_part_of_the_chunk():
    s = ChunkScheduler(spec(), ReplaceMerge(), threshold=6, retry_after_s=10.0)
    s.on_reply(chunk(0), tick=0, now=0.0)  # covers ticks 0..7
    assert s.should_request(tick=2, now=0.1)
    s.on_request(Ticket(1, tick=2, sent_at=0.1))  # on its way: will cover up to tick 10
    assert not s.should_request(tick=3, now=0.15)
    assert s.should_request(tick=4, now=0.2)  # even the chunk in flight will not last: ask again
    s.on_request(Ticket(2, tick=4, sent_at=0.2))
    assert s.covered_until(0.2) == 12 and s.stats.retries == 0
    s.on_reply(chunk(2, rid=1), tick=8, now=0.4)
    assert s.in_flight  # request 2 is still on its way
