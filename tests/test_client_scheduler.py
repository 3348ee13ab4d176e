"""Chunk scheduler: tick alignment, dropping, ordering, thresholds, retries, coarse-then-final."""

import math

import numpy as np
import pytest

from csp_client.merges import CrossfadeMerge, EnsembleMerge, Junction, ReplaceMerge, SpectralMerge, make_merge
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


# --- the executed prefix the spectral merge sees (issue 15: stored one tick off) -----------------
def _plan(s, ticks):
    return np.array([s.action(t) for t in ticks])


def _expected_spectral(merge, prefix, old, new, head):
    out = np.zeros_like(new)
    merge.merge(Junction(prefix, head, old, np.ones(old.shape[0]), new, out, np.zeros(new.shape[0])))
    return out


def test_the_spectral_merge_sees_exactly_the_actions_executed_at_their_ticks():
    """Plan 0.5 for ticks 0..7; the robot executed something else (the safety filter ramped up
    from rest): 0.0, 0.1, 0.3, 0.45. A chunk asked for at tick 2 arrives when tick 4 is next:
    its prefix must be what was executed at ticks 2 and 3, nothing else."""
    m = SpectralMerge(range(6), split=2)
    s = ChunkScheduler(spec(), m)
    assert s.on_reply(chunk(0, value=0.5, rid=1), tick=0, now=0.0)
    executed = {0: 0.0, 1: 0.1, 2: 0.3, 3: 0.45}
    for t, v in executed.items():
        s.record_executed(t, np.full(A, v))
    new = chunk(2, value=0.9, rid=2)
    assert s.on_reply(new, tick=4, now=0.2)
    got = _plan(s, range(4, 10))

    def merged(prefix_values):
        prefix = np.array([np.full(A, v) for v in prefix_values])
        return _expected_spectral(m, prefix, np.full((4, A), 0.5), new.actions[2:], new.actions[:2])

    np.testing.assert_allclose(got, merged([executed[2], executed[3]]), rtol=0, atol=1e-12)
    # the data tells the ticks apart: stored one tick late or early, the first action moves a lot
    for wrong in ([executed[1], executed[2]], [executed[3], 0.9]):
        assert abs(merged(wrong)[0, 0] - got[0, 0]) > 0.05
    assert abs(got[0, 0] - executed[3]) < 0.1  # continues from the executed 0.45, not the new 0.9


def test_a_tick_not_recorded_falls_back_to_the_chunks_own_prediction():
    m = SpectralMerge(range(6), split=2)
    s = ChunkScheduler(spec(), m)
    s.on_reply(chunk(0, value=0.5, rid=1), tick=0, now=0.0)
    s.record_executed(2, np.full(A, 0.3))  # tick 3 was never recorded
    new = chunk(2, value=0.9, rid=2)
    s.on_reply(new, tick=4, now=0.2)
    prefix = np.array([np.full(A, 0.3), new.actions[1]])  # tick 3: no correction there
    want = _expected_spectral(m, prefix, np.full((4, A), 0.5), new.actions[2:], new.actions[:2])
    np.testing.assert_allclose(_plan(s, range(4, 10)), want, rtol=0, atol=1e-12)


def test_executed_actions_of_an_earlier_episode_or_lap_of_the_ring_are_never_used():
    m = SpectralMerge(range(6), split=2)
    s = ChunkScheduler(spec(), m)
    s.on_reply(chunk(0, value=0.5, rid=1), tick=0, now=0.0)
    for t in range(8):
        s.record_executed(t, np.full(A, 7.0))  # an earlier episode's history
    s.reset()
    s.on_reply(chunk(0, value=0.5, rid=3), tick=0, now=1.0)
    new = chunk(1, value=0.9, rid=4)
    s.on_reply(new, tick=3, now=1.1)  # ticks 1, 2 executed in this episode but not recorded
    want = _expected_spectral(m, new.actions[:2], np.full((5, A), 0.5), new.actions[2:], new.actions[:2])
    np.testing.assert_allclose(_plan(s, range(3, 9)), want, rtol=0, atol=1e-12)
    # one lap of the history ring later (2K + 2 ticks) the slot of tick t holds tick t + 18
    cap = 2 * K + 2
    r = ChunkScheduler(spec(), m)
    r.record_executed(5, np.full(A, 7.0))
    r.on_reply(chunk(cap + 4, value=0.5, rid=1), tick=cap + 4, now=0.0)
    new = chunk(cap + 5, value=0.9, rid=2)
    r.on_reply(new, tick=cap + 6, now=0.1)  # prefix tick cap + 5 shares tick 5's slot
    want = _expected_spectral(m, new.actions[:1], np.full((6, A), 0.5), new.actions[1:], new.actions[:1])
    np.testing.assert_allclose(_plan(r, range(cap + 6, cap + 13)), want, rtol=0, atol=1e-12)


def test_a_chunk_starting_at_the_next_tick_has_no_prefix():
    m = SpectralMerge(range(6), split=2)
    s = ChunkScheduler(spec(), m)
    s.on_reply(chunk(0, value=0.5, rid=1), tick=0, now=0.0)
    for t in range(4):
        s.record_executed(t, np.full(A, 0.2))
    new = chunk(4, value=0.9, rid=2)
    s.on_reply(new, tick=4, now=0.2)
    want = _expected_spectral(m, np.zeros((0, A)), np.full((4, A), 0.5), new.actions, new.actions[:0])
    np.testing.assert_allclose(_plan(s, range(4, 12)), want, rtol=0, atol=1e-12)


# --- chunk checks at their boundaries ----------------------------------------------------------
def test_chunk_shapes_at_the_limits():
    s = ChunkScheduler(spec(), ReplaceMerge())
    one = Chunk(0, np.full((1, A), 0.5), Stage.FINAL, 1)
    assert s.on_reply(one, tick=0, now=0.0) is Verdict.MERGED  # a one-action chunk is a chunk
    assert s.action(0)[0] == 0.5 and s.action(1) is None
    for bad in (np.zeros((K + 1, A)), np.zeros(A), np.zeros((1, K, A)), np.zeros((0, A))):
        assert s.on_reply(Chunk(1, bad, Stage.FINAL, 2), tick=1, now=0.0) is Verdict.INVALID
    wide = ChunkScheduler(spec_k(4), ReplaceMerge())  # K = 4 < A = 7: rows are checked, not columns
    assert wide.on_reply(Chunk(0, np.zeros((4, A)), Stage.FINAL, 1), tick=0, now=0.0)
    assert wide.on_reply(Chunk(1, np.zeros((5, A)), Stage.FINAL, 2), tick=1, now=0.0) is Verdict.INVALID


def spec_k(k):
    return PolicySpec(chunk=k, control_hz=20.0, action_dim=A, split=1, spectral_dims=tuple(range(6)),
                      gripper_dims=(6,), observation=(ObservationField("robot0_eef_pos", (3,)),))  # fmt: skip


def test_stale_is_decided_by_the_chunks_length_and_counts_every_dropped_action():
    s = ChunkScheduler(spec(), ReplaceMerge())
    assert s.stats.dropped_ticks == 0
    assert s.on_reply(chunk(2, rid=1), tick=9, now=0.0)  # ticks 2..9: tick 9 still to come
    assert s.action(9)[0] == 9 and s.stats.dropped_ticks == 7
    assert s.on_reply(chunk(3, rid=2), tick=11, now=0.0) is Verdict.STALE  # 3..10, all executed
    assert s.stats.dropped_ticks == 7 + 8
    assert s.on_reply(chunk(5, rid=3), tick=13, now=0.0) is Verdict.STALE  # ends exactly at tick 13
    assert s.stats.dropped_ticks == 7 + 8 + 8
    fresh = ChunkScheduler(spec(), ReplaceMerge())
    assert fresh.on_reply(chunk(-200, rid=4), tick=0, now=0.0) is Verdict.STALE  # a corrupt start tick


def test_a_chunk_may_start_up_to_k_ticks_ahead_and_lands_at_its_ticks():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_reply(chunk(0, rid=1), tick=0, now=0.0)
    assert s.on_reply(chunk(8, value=2.0, rid=2), tick=0, now=0.0)  # right after the plan: 16 ticks
    assert s.action(7)[0] == 7 and s.action(8)[0] == 2.0 and s.action(15)[0] == 2.0 and s.remaining(0) == 16
    assert s.on_reply(chunk(K + 2, rid=3), tick=1, now=0.0) is Verdict.INVALID  # 9 ahead of tick 1
    g = ChunkScheduler(spec(), ReplaceMerge())
    g.on_reply(chunk(0, rid=1), tick=0, now=0.0)
    assert g.on_reply(chunk(10, value=2.0, rid=2), tick=4, now=0.0)  # ticks 8, 9: nothing planned
    assert g.action(7)[0] == 7 and g.action(10)[0] == 2.0 and g.action(17)[0] == 2.0
    assert g.action(8) is None and g.action(9) is None  # the gap is starvation, not a zero action
    assert g.remaining(4) == 14  # the plan still reaches tick 17


@pytest.mark.parametrize("merge", ["replace", "crossfade", "ensemble", "spectral"])
def test_a_gap_stays_starvation_for_every_merge(merge):
    s = ChunkScheduler(spec(), make_merge(merge, dims=range(6), split=2, chunk=K))
    s.on_reply(chunk(0, value=1.0, rid=1), tick=0, now=0.0)  # ticks 0..7
    assert s.on_reply(chunk(10, value=3.0, rid=3), tick=2, now=0.0)  # ticks 10..17: 8 and 9 are holes
    assert s.action(8) is None and s.action(9) is None
    assert s.on_reply(chunk(6, value=5.0, rid=2), tick=3, now=0.0) is Verdict.OUT_OF_ORDER  # answered last
    assert s.action(8) is None and s.action(9) is None and s.action(10) is not None


def test_an_ensemble_future_chunk_averages_over_the_overlap_only():
    s = ChunkScheduler(spec(), EnsembleMerge(m=0.0))
    s.on_reply(chunk(0, value=1.0, rid=1), tick=0, now=0.0)
    s.on_reply(chunk(4, value=3.0, rid=2), tick=0, now=0.0)  # overlap: ticks 4..7
    np.testing.assert_allclose(_plan(s, range(0, 12))[:, 0], [1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3])


def test_a_future_chunk_overlapping_the_plan_is_merged_over_the_overlap_only():
    s = ChunkScheduler(spec(), CrossfadeMerge())
    s.on_reply(chunk(0, value=0.0, rid=1), tick=0, now=0.0)
    s.on_reply(chunk(4, value=1.0, rid=2), tick=1, now=0.0)  # overlap: ticks 4..7
    np.testing.assert_allclose(_plan(s, range(4, 12))[:, 0], [0.2, 0.4, 0.6, 0.8, 1, 1, 1, 1])
    assert np.all(_plan(s, range(1, 4))[:, 0] == 0.0)


def test_a_chunk_after_the_plan_ran_dry_is_taken_as_it_is():
    """Nothing left to crossfade with: the starved ticks' rows are not blended in."""
    for merge in (CrossfadeMerge(), SpectralMerge(range(6), split=2), EnsembleMerge(m=0.0)):
        s = ChunkScheduler(spec(), merge)
        s.on_reply(chunk(0, value=5.0, rid=1), tick=0, now=0.0)
        for t in range(8):
            s.record_executed(t, np.full(A, 5.0))
        assert s.on_reply(chunk(10, value=1.0, rid=2), tick=10, now=0.5)
        assert np.all(_plan(s, range(10, 18)) == 1.0), merge.name
        assert s.action(9) is None and s.remaining(10) == 8


# --- requests, retries, latency -------------------------------------------------------------------
def test_defaults_threshold_retry_and_latency():
    s = ChunkScheduler(spec(hz=20.0), ReplaceMerge())
    assert s.threshold == 1 + 1 + 1  # 50 ms at 20 Hz, the pickup tick, a margin of 1
    assert s.retry_after == pytest.approx(0.5)  # twice 0.25 s before anything was measured
    assert ChunkScheduler(spec(), ReplaceMerge(), retry_after_s=0.2).retry_after == 0.2
    assert ChunkScheduler(spec(), ReplaceMerge(), threshold=0).threshold == 0  # ask only when dry
    with pytest.raises(ValueError, match=r"^threshold must be >= 0$"):
        ChunkScheduler(spec(), ReplaceMerge(), threshold=-1)
    t = LatencyTracker()
    assert t.initial_s == 0.05 and t.p90 == 0.05 and t.p99 == 0.05 and t.count == 0
    assert s.last_chunk_at == -math.inf and s.stats.last_error == "" and s.stats.dropped_ticks == 0


def test_latency_percentiles_over_a_window_of_32():
    t = LatencyTracker()
    t.add(0.0)  # a zero latency is a measurement (a loopback server, a coarse clock)
    assert t.count == 1 and t.p90 == 0.0
    for v in np.arange(1, 11) / 100:
        t.add(float(v))
    vals = np.r_[0.0, np.arange(1, 11) / 100]
    assert t.p90 == pytest.approx(np.percentile(vals, 90)) and t.p99 == pytest.approx(np.percentile(vals, 99))
    for _ in range(32):
        t.add(1.0)
    for _ in range(32):
        t.add(0.1)
    assert t.p99 == pytest.approx(0.1) and t.count == 75  # the 1.0 s samples have left the window


def test_expiry_at_the_exact_timeout_and_only_for_the_old_request():
    s = ChunkScheduler(spec(), ReplaceMerge(), threshold=20, retry_after_s=0.25)
    s.on_request(Ticket(1, tick=0, sent_at=0.25))
    s.on_request(Ticket(2, tick=1, sent_at=0.375))
    assert s.expire(0.5) == (Ticket(1, 0, 0.25),)  # exactly retry_after: presumed lost
    assert s.in_flight and s.stats.retries == 1  # request 2 is still on its way
    assert s.expire(0.625) == (Ticket(2, 1, 0.375),) and s.stats.retries == 2
    # the monotonic clock's origin is arbitrary: times may be negative
    n = ChunkScheduler(spec(), ReplaceMerge(), retry_after_s=0.25)
    n.on_request(Ticket(3, tick=0, sent_at=-1.0))
    assert n.expire(-0.75) == (Ticket(3, 0, -1.0),)


def test_at_most_max_in_flight_requests():
    s = ChunkScheduler(spec(), ReplaceMerge(), threshold=100, retry_after_s=10.0)
    for i in range(ChunkScheduler.MAX_IN_FLIGHT):
        assert s.should_request(tick=i, now=0.0)
        s.on_request(Ticket(i + 1, tick=i, sent_at=0.0))
    assert not s.should_request(tick=8, now=0.0)


def test_an_error_reply_ends_its_request_and_its_message_has_no_empty_field():
    s = ChunkScheduler(spec(), ReplaceMerge(), retry_after_s=10.0)
    s.on_request(Ticket(5, tick=0, sent_at=0.0))
    assert s.on_reply(ReplyError("UNAVAILABLE", "loading", request_id=5), tick=0, now=0.1) is Verdict.ERROR
    assert not s.in_flight and s.stats.last_error == "UNAVAILABLE: loading"


def test_merged_chunks_stamp_last_chunk_at_and_coarse_chunks_are_counted():
    s = ChunkScheduler(spec(), ReplaceMerge(), use_coarse=True)
    s.on_reply(chunk(0, rid=1), tick=0, now=3.5)
    assert s.last_chunk_at == 3.5
    s.on_reply(chunk(1, stage=Stage.COARSE, rid=2), tick=1, now=4.0)
    s.on_reply(chunk(2, stage=Stage.COARSE, rid=3), tick=2, now=4.5)
    assert s.stats.accepted_coarse == 2 and s.last_chunk_at == 4.5
    s.on_reply(chunk(0, rid=0), tick=3, now=5.0)  # refused: the stamp stays
    assert s.last_chunk_at == 4.5


# --- coarse then final, ensembles -----------------------------------------------------------------
def test_ensemble_refine_replaces_the_coarse_prediction_at_every_tick():
    """Chunk 1 (value 0) plans ticks 0..7; coarse 2 (value 4) then its final (value 2) from tick 2:
    the final chunk takes the coarse one's place in the average, tick by tick."""
    s = ChunkScheduler(spec(), EnsembleMerge(m=0.0), use_coarse=True)
    s.on_reply(chunk(0, value=0.0, rid=1), tick=0, now=0.0)
    s.on_reply(chunk(2, value=4.0, stage=Stage.COARSE, rid=2), tick=2, now=0.1)
    np.testing.assert_allclose(_plan(s, range(2, 10))[:, 0], [2, 2, 2, 2, 2, 2, 4, 4])
    s.on_reply(chunk(2, value=2.0, stage=Stage.FINAL, rid=2), tick=3, now=0.2)
    np.testing.assert_allclose(_plan(s, range(3, 10))[:, 0], [1, 1, 1, 1, 1, 2, 2])


def test_ensemble_with_distinct_request_ids_accumulates():
    s = ChunkScheduler(spec(), EnsembleMerge(m=0.0))
    for i, v in enumerate((0.0, 3.0, 6.0)):
        s.on_reply(chunk(i, value=v, rid=i), tick=i, now=0.0)
    assert s.action(2)[0] == pytest.approx(3.0) and s.action(8)[0] == pytest.approx(4.5)


def test_after_clear_a_late_final_does_not_bring_the_dropped_plan_back():
    s = ChunkScheduler(spec(), EnsembleMerge(m=0.0), use_coarse=True)
    s.on_reply(chunk(0, value=4.0, rid=1), tick=0, now=0.0)
    s.on_reply(chunk(1, value=8.0, stage=Stage.COARSE, rid=1), tick=1, now=0.0)
    s.clear()  # the link went down
    assert s.on_reply(chunk(1, value=2.0, stage=Stage.FINAL, rid=1), tick=2, now=0.5)
    np.testing.assert_allclose(_plan(s, range(2, 9))[:, 0], 2.0)


def test_clear_leaves_no_action_at_any_tick():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_reply(chunk(0, rid=1), tick=0, now=0.0)
    s.clear()
    assert s.action(0) is None and s.remaining(0) == 0


def test_dropped_ticks_add_up_over_merges():
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_reply(chunk(0, rid=1), tick=3, now=0.0)  # ticks 0..2 already executed
    s.on_reply(chunk(2, rid=2), tick=4, now=0.0)  # ticks 2, 3
    assert s.stats.dropped_ticks == 3 + 2


def test_restart_refuses_what_was_asked_before_it_until_the_next_request():
    """A camera failed: the plan is dropped, and no chunk asked for before (even one still on
    its way, or a later-numbered one) may run; the first request after it opens the gate."""
    s = ChunkScheduler(spec(), ReplaceMerge())
    s.on_request(Ticket(1, tick=0, sent_at=0.0))
    s.on_reply(chunk(0, rid=1), tick=0, now=0.0)
    s.on_request(Ticket(2, tick=2, sent_at=0.1))
    s.restart()
    assert s.action(2) is None and not s.in_flight
    for rid in (2, 3):
        assert s.on_reply(chunk(2, rid=rid), tick=3, now=0.2) is Verdict.FOREIGN
    s.on_request(Ticket(5, tick=4, sent_at=0.3))
    assert s.on_reply(chunk(3, rid=4), tick=4, now=0.35) is Verdict.FOREIGN  # from before the request
    assert s.on_reply(chunk(4, rid=5), tick=4, now=0.4) is Verdict.MERGED
    assert s.action(4)[0] == 4
