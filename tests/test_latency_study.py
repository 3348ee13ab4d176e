"""The latency study's core on sim time: delays in ticks, modes, jerk, statistics, resume."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from csp_client.merges import CrossfadeMerge, SpectralMerge
from csp_training import latency_study
from csp_training.latency_sim import (
    MODES,
    DelayProfile,
    Mode,
    OraclePolicy,
    boundary_metrics,
    delay_stream,
    get_mode,
    register_mode,
    run_episode,
)


class LineEnv:
    """A 1-D stand-in with the PandaEnv surface the harness uses: the hand's x integrates vx."""

    action_dim = 7
    control_hz = 20.0
    instruction = "go"

    def __init__(self, max_steps: int = 60, goal: float = 10.0) -> None:
        self.max_steps = max_steps
        self.goal = goal
        self.controller = SimpleNamespace(finger_target=0.04)  # open
        self.x = 0.0
        self.t = 0
        self.log: list[np.ndarray] = []

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.x, self.t = 0.0, 0
        self.log = []
        return self.observe()

    def observe(self) -> dict[str, np.ndarray]:
        return {"x": np.array([self.x]), "t": np.array([float(self.t)])}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        a = np.asarray(action, dtype=np.float64).copy()
        self.log.append(a)
        self.x += a[0] / self.control_hz
        self.t += 1
        success = self.x >= self.goal
        done = success or self.t >= self.max_steps
        return self.observe(), float(success), done, {"success": success, "failure": False}

    def get_state(self) -> np.ndarray:
        return np.array([self.x, float(self.t)])

    def set_state(self, s: np.ndarray) -> None:
        self.x, self.t = float(s[0]), int(s[1])

    def expert_action(self) -> Any:
        return SimpleNamespace(action=np.array([1.0, 0, 0, 0, 0, 0, -1.0]))


STAMP = 0.5


class StampPolicy:
    """Chunk row i of the request made at tick t is ``[t + 0.5 + i/100, ...]``: which request and
    which row was executed can be read off every action (and none is zero, as holding still is)."""

    split = 0
    cameras: tuple[str, ...] = ()
    image_size = 96

    def __init__(self, chunk: int = 8) -> None:
        self.chunk = chunk
        self.requests: list[int] = []
        self.committed: list[np.ndarray | None] = []

    def __call__(self, env: Any, obs: dict, committed: np.ndarray | None) -> np.ndarray:
        t = int(obs["t"][0])
        self.requests.append(t)
        self.committed.append(committed)
        out = np.zeros((self.chunk, 7))
        out[:, 0] = t + STAMP + np.arange(self.chunk) / 100.0
        out[:, 6] = -1.0
        return out


def _run(
    mode: str, latency_ms: float, *, chunk: int = 8, steps: int = 40, horizon: int = 4, jitter: float = 0.0
):
    env = LineEnv(max_steps=steps, goal=1e9)
    pol = StampPolicy(chunk)
    out = run_episode(
        env,
        pol,
        get_mode(mode),
        DelayProfile(latency_ms, jitter),
        0,
        delay_stream(0, 0, latency_ms, jitter),
        horizon=horizon,
        keep_actions=True,
    )
    return env, pol, out


@pytest.mark.parametrize("d", [0, 1, 2, 6])
def test_aligned_chunk_arrives_exactly_d_ticks_later(d: int) -> None:
    """Request at tick 0, answer at tick d: ticks 0..d-1 hold still, tick d runs row d of it."""
    _, pol, out = _run("replace", 1000.0 * d / 20.0)
    acts = out.actions
    assert pol.requests[0] == 0
    np.testing.assert_array_equal(acts[:d, :6], 0.0)
    assert acts[d, 0] == pytest.approx(STAMP + d / 100.0)
    assert out.delays[0] == d
    # every executed plan action is its request's row (tick - request tick): aligned in time
    held = 0
    for t in range(d, len(acts)):
        if not acts[t, :6].any():  # starved: the first reply's latency was not known yet
            held += 1
            continue
        req = math.floor(acts[t, 0] + 1e-9)
        assert acts[t, 0] == pytest.approx(req + STAMP + (t - req) / 100.0), t
    assert out.held_ticks == d + held


@pytest.mark.parametrize("d", [0, 2, 6])
def test_naive_starts_each_chunk_at_its_first_action(d: int) -> None:
    _, pol, out = _run("naive", 1000.0 * d / 20.0)
    acts = out.actions
    np.testing.assert_array_equal(acts[:d, :6], 0.0)
    assert acts[d, 0] == pytest.approx(STAMP)  # row 0 of the request of tick 0, at tick d
    arrivals = [r + d for r in pol.requests]
    for r, a in zip(pol.requests[1:], arrivals[1:], strict=False):
        if a < len(acts):
            assert acts[a, 0] == pytest.approx(r + STAMP), (r, a)


@pytest.mark.parametrize("d", [0, 1, 3, 6])
def test_sync_holds_still_until_each_chunk_arrives(d: int) -> None:
    h = 4
    _, pol, out = _run("sync", 1000.0 * d / 20.0, horizon=h, steps=50)
    acts = out.actions
    # cycles of d held ticks then h ticks of one chunk from its first row, request when used up
    for i, r in enumerate(pol.requests):
        assert r == i * (d + h), pol.requests
        start = r + d
        np.testing.assert_array_equal(acts[r:start, :6], 0.0)
        rows = acts[start : start + h, 0]
        np.testing.assert_allclose(rows, r + STAMP + np.arange(len(rows)) / 100.0)
    assert out.held_ticks == sum(min(d, len(acts) - r) for r in pol.requests)
    # held before the first chunk: the controller's open (-0.5, the same opening); after: the command in force
    np.testing.assert_array_equal(acts[:d, 6], -0.5)
    np.testing.assert_array_equal(acts[d:, 6], -1.0)


def test_holding_before_the_first_chunk_keeps_the_controllers_gripper() -> None:
    env = LineEnv(max_steps=10, goal=1e9)
    env.controller.finger_target = 0.0  # closed at reset
    pol = StampPolicy(8)
    out = run_episode(
        env, pol, get_mode("replace"), DelayProfile(150.0), 0, delay_stream(0, 0, 150, 0), keep_actions=True
    )
    assert out.actions[0, 6] == pytest.approx(0.5)  # >= 0.5: the controller's fully closed command
    np.testing.assert_array_equal(out.actions[:3, :6], 0.0)


def test_replace_requests_before_the_plan_runs_out() -> None:
    """Async: the scheduler's threshold follows the measured (sim-time) latency: no starvation after
    the first chunk at a constant delay shorter than the chunk."""
    _, _, out = _run("replace", 150.0, chunk=8, steps=60)
    assert out.held_ticks == 3  # only the first wait


def test_delay_profile_constant_and_jittered() -> None:
    assert DelayProfile(300.0).draw(np.random.default_rng(0), 20.0) == 6
    assert DelayProfile(0.0, 30.0).draw(np.random.default_rng(0), 20.0) == 0  # 0 ms stays exact
    p = DelayProfile(200.0, 30.0)
    a = [p.draw(delay_stream(1, 2, 200, 30), 20.0) for _ in range(3)]
    b = [p.draw(delay_stream(1, 2, 200, 30), 20.0) for _ in range(3)]
    assert a == b  # seeded
    rng = np.random.default_rng(5)
    draws = [p.draw(rng, 1000.0) for _ in range(4000)]  # 1 kHz: ticks are ms
    lost = sum(x is None for x in draws)
    got = np.array([x for x in draws if x is not None], dtype=float)
    assert 0.01 < lost / 4000 < 0.03
    base = got[got < 190 + 100]  # without spikes
    assert abs(np.mean(base) - 200.0) < 3.0 and 25.0 < np.std(base) < 35.0
    spikes = np.mean(got > 200 + 100)
    assert 0.03 < spikes < 0.07
    with pytest.raises(ValueError):
        DelayProfile(-1.0)
    with pytest.raises(ValueError):
        DelayProfile(100.0, loss_prob=1.0)


def test_lost_requests_are_asked_again() -> None:
    env = LineEnv(max_steps=80, goal=1e9)
    pol = StampPolicy(8)
    prof = DelayProfile(100.0, 20.0, loss_prob=0.3)
    out = run_episode(env, pol, get_mode("replace"), prof, 0, np.random.default_rng(3), keep_actions=True)
    assert out.lost > 0 and out.requests == len(pol.requests)
    assert out.held_ticks < 40  # the scheduler's retry filled the gaps


def test_boundary_metrics_definition() -> None:
    v = np.zeros((6, 7))
    v[3:, 0] = 0.1  # a velocity step of 0.1 m/s at tick 3, where chunk 1 took over
    src = np.array([0, 0, 0, 1, 1, 1])
    jerk, jump, n = boundary_metrics(v, src, 20.0)
    assert n == 1 and jump == pytest.approx(0.1) and jerk == pytest.approx(0.1 * 400)
    # a kink: constant acceleration then flat, at the switch
    v = np.zeros((6, 7))
    v[:, 1] = [0.0, 0.01, 0.02, 0.02, 0.02, 0.02]
    jerk, jump, n = boundary_metrics(v, src, 20.0)
    assert jerk == pytest.approx(0.01 * 400) and jump == pytest.approx(0.0, abs=1e-12)
    # the switch at tick 1 has no a_{b-2}: not counted; no switch: NaN
    assert boundary_metrics(v, np.array([0, 1, 1, 1, 1, 1]), 20.0)[2] == 0
    assert math.isnan(boundary_metrics(v, np.zeros(6), 20.0)[0])
    # the gripper and angular dims do not count
    g = np.zeros((6, 7))
    g[3:, 3:] = 1.0
    assert boundary_metrics(g, src, 20.0)[0] == 0.0


def test_sync_switches_count_hold_and_resume() -> None:
    _, pol, out = _run("sync", 100.0, horizon=4, steps=24)
    # every chunk start and every chunk end is a switch (hold -> chunk, chunk -> hold)
    assert out.switches == 2 * len(pol.requests) - 1 - (out.steps < 24)


def test_modes_registry_and_real_client_merges() -> None:
    assert {"sync", "naive", "replace", "crossfade", "ensemble", "spectral"} <= set(MODES)
    assert get_mode("sync").hold and not get_mode("naive").aligned and get_mode("spectral").aligned
    with pytest.raises(ValueError, match="already exists"):
        register_mode(Mode("sync"))
    with pytest.raises(ValueError, match="unknown mode"):
        get_mode("project")
    from csp_client import scheduler as sched_mod

    made: list[Any] = []
    real = sched_mod.ChunkScheduler.__init__

    def spy(self: Any, spec: Any, merge: Any, **kw: Any) -> None:
        made.append(merge)
        real(self, spec, merge, **kw)

    sched_mod.ChunkScheduler.__init__ = spy  # type: ignore[method-assign]
    try:
        _run("spectral", 100.0, steps=5)
        _run("crossfade", 100.0, steps=5)
    finally:
        sched_mod.ChunkScheduler.__init__ = real  # type: ignore[method-assign]
    assert isinstance(made[0], SpectralMerge) and isinstance(made[1], CrossfadeMerge)


def test_committed_prefix_is_sent_only_by_modes_that_ask() -> None:
    env = LineEnv(max_steps=30, goal=1e9)
    pol = StampPolicy(8)
    mode = Mode("test_commit", "replace", sends_committed=True)
    run_episode(env, pol, mode, DelayProfile(100.0), 0, delay_stream(0, 0, 100, 0))
    later = [c for c in pol.committed[1:] if c is not None]
    assert later and all(c.ndim == 2 and c.shape[1] == 7 for c in later)
    assert any(len(c) for c in later)
    _, pol2, _ = _run("replace", 100.0, steps=30)
    assert all(c is None for c in pol2.committed)


def test_oracle_at_zero_latency_is_the_expert_and_leaves_the_state_alone() -> None:
    from csp_sim.env import PandaEnv

    env = PandaEnv("intercept")
    env.reset(3)
    expert = []
    for _ in range(env.max_steps):
        a = env.expert_action().action
        expert.append(a)
        _, _, done, info = env.step(a)
        if done:
            break
    assert info["success"]
    env.reset(3)
    before = env.get_state()
    chunk = OraclePolicy(16)(env, env.observe(), None)
    np.testing.assert_array_equal(env.get_state(), before)
    np.testing.assert_array_equal(chunk, np.array(expert[:16]))
    out = run_episode(
        env,
        OraclePolicy(16),
        get_mode("replace"),
        DelayProfile(0.0),
        3,
        delay_stream(0, 0, 0, 0),
        keep_actions=True,
    )
    assert out.success and out.steps == len(expert)
    np.testing.assert_array_equal(out.actions, np.array(expert))
    env.close()


def _record(task: str, mode: str, lat: int, seed: int, outcomes: list[int], jerk: float = 1.0) -> dict:
    return {
        "policy": "oracle",
        "task": task,
        "mode": mode,
        "latency_ms": lat,
        "jitter_ms": 0.0,
        "seed": seed,
        "episodes": len(outcomes),
        "outcomes": outcomes,
        "per_episode": [{"jerk": jerk, "vel_jump": 0.1} for _ in outcomes],
    }


def test_summary_pairs_with_zero_ms_and_with_sync() -> None:
    recs = [
        _record("t", "sync", 0, 0, [1, 1, 1, 1]),
        _record("t", "sync", 300, 0, [1, 0, 0, 0], jerk=9.0),
        _record("t", "replace", 0, 0, [1, 1, 1, 1]),
        _record("t", "replace", 300, 0, [1, 1, 1, 0]),
    ]
    rows = {(r["mode"], r["latency_ms"]): r for r in latency_study.summary_cells(recs)}
    assert rows[("sync", 300)]["success"] == 0.25 and rows[("sync", 300)]["jerk"] == 9.0
    assert rows[("sync", 300)]["vs_0ms"]["mean"] == pytest.approx(-0.75)
    assert rows[("replace", 300)]["vs_sync"]["mean"] == pytest.approx(0.5)
    assert rows[("sync", 0)]["vs_0ms"] is None and rows[("sync", 300)]["vs_sync"] is None
    lo, hi = rows[("replace", 300)]["ci95"]
    assert lo <= 0.75 <= hi
    table = latency_study.markdown_table(recs)
    assert "| sync | 300 ms | 25 [" in table and "-75" in table


def test_cli_runs_a_cell_and_resume_skips_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--out", str(tmp_path), "--tasks", "intercept", "--latencies", "0,100", "--modes", "sync,replace"]
    argv += ["--seeds", "0", "--episodes", "1", "--json", "--quiet"]
    assert latency_study.main(argv) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["cells_run"] == 4 and first["cells_skipped"] == 0
    cells = {(c["mode"], c["latency_ms"]): c for c in first["cells"]}
    assert set(cells) == {("sync", 0), ("sync", 100), ("replace", 0), ("replace", 100)}
    assert set(next(iter(cells.values()))) >= {"task", "mode", "latency_ms", "success", "ci95", "jerk"}
    assert (tmp_path / "table.md").exists() and (tmp_path / "latency.png").exists()
    # a finished cell is kept as it is: doctor one and run again
    path = tmp_path / "results" / "oracle_intercept_sync_100ms_s0.json"
    rec = json.loads(path.read_text())
    rec["outcomes"], rec["per_episode"][0]["jerk"] = [0], 123.0
    path.write_text(json.dumps(rec))
    assert latency_study.main(argv) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["cells_run"] == 0 and second["cells_skipped"] == 4
    again = {(c["mode"], c["latency_ms"]): c for c in second["cells"]}
    assert again[("sync", 100)]["success"] == 0.0 and again[("sync", 100)]["jerk"] == 123.0


def test_cli_refuses_unknown_modes_and_bad_lists(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert latency_study.main(["--out", str(tmp_path), "--modes", "sync,project"]) == 2
    assert "project" in capsys.readouterr().err
    assert latency_study.main(["--out", str(tmp_path), "--latencies", "0,-1"]) == 2
    assert latency_study.main(["--out", str(tmp_path), "--tasks", "nope", "--modes", "sync"]) == 2


def test_bundle_policy_runs_in_process(tmp_path: Path) -> None:
    """Any exported bundle is a policy of the harness: its chunk maps onto the sim's 7 dims."""
    from support.bundles import FixtureConfig, build_bundle

    from csp_sim.env import PandaEnv
    from csp_training.latency_sim import BundlePolicy

    build_bundle(tmp_path / "b", FixtureConfig(instructions=("touch the sliding puck",)))
    pol = BundlePolicy(str(tmp_path / "b"))
    assert pol.chunk == 16 and pol.split == 4 and pol.cameras == ()
    env = PandaEnv("intercept")
    obs = env.reset(0)
    chunk = pol(env, obs, None)
    assert chunk.shape == (16, 7) and np.isfinite(chunk).all()
    again = pol(env, obs, None)
    np.testing.assert_array_equal(chunk, again)
    out = run_episode(env, pol, get_mode("spectral"), DelayProfile(100.0), 0, delay_stream(0, 0, 100, 0))
    assert out.steps > 0 and out.requests >= 1
    env.close()
