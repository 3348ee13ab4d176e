"""Teleoperation noise: the appendix ranges, reproducibility, and the documented choices."""

import json

import numpy as np
import pytest

from csp_core.noise import REGIMES, EpisodeNoise, TeleopNoise, noise_regime
from csp_core.spectral import dct

SCALE = np.array([0.25, 0.25, 0.25, 1.0, 1.0, 1.0, 1.0])


def run(regime, seed, steps=200, action=None, critical=lambda t: False):
    noise = TeleopNoise(noise_regime(regime), SCALE, seed)
    a = np.full(7, 0.1) if action is None else action
    out = np.array([noise(a, t / steps, critical(t)) for t in range(steps)])
    return noise, out - a


def test_regimes_hold_exactly_the_appendix_ranges():
    low, high = REGIMES["low"], REGIMES["high"]
    assert (low.rho, low.sigma, low.s0, low.k) == ((0.40, 0.65), (0.22, 0.35), (0.05, 0.10), (0.15, 0.28))
    assert (low.n_bursts, low.burst_len, low.sigma_b) == ((0, 4), (2, 4), (0.06, 0.12))
    assert (low.decay_window, low.clip) == ((0.25, 0.40), (0.22, 0.36))
    assert (high.rho, high.sigma, high.s0, high.k) == ((0.60, 0.90), (0.45, 0.75), (0.12, 0.22), (0.32, 0.55))
    assert (high.n_bursts, high.burst_len, high.sigma_b) == ((0, 6), (2, 5), (0.16, 0.32))
    assert (high.decay_window, high.clip) == ((0.15, 0.30), (0.45, 0.75))


@pytest.mark.parametrize("regime", ["low", "high"])
def test_sampled_parameters_lie_in_the_ranges(regime):
    r = REGIMES[regime]
    for seed in range(50):
        p = TeleopNoise(r, SCALE, seed).params
        assert r.rho[0] <= p.rho <= r.rho[1] and r.sigma[0] <= p.sigma <= r.sigma[1]
        assert np.all((r.s0[0] <= p.s0) & (p.s0 <= r.s0[1])) and r.k[0] <= p.k <= r.k[1]
        assert np.all((r.clip[0] <= p.clip) & (p.clip <= r.clip[1]))
        assert r.n_bursts[0] <= p.burst_starts.size <= r.n_bursts[1]
        assert np.all((r.burst_len[0] <= p.burst_lens) & (p.burst_lens <= r.burst_len[1]))


def test_seeded_and_reproducible():
    _, a = run("high", 7)
    _, b = run("high", 7)
    _, c = run("high", 8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_none_is_identity():
    _, d = run("none", 0)
    assert not d.any()


def test_perturbation_clipped_per_dim_in_normalized_units_and_gripper_untouched():
    noise, d = run("high", 3)
    assert not d[:, 6].any()
    bound = noise.params.clip * SCALE[:6]
    assert np.all(np.abs(d[:, :6]) <= bound + 1e-12)


def test_mask_disables_noise_on_critical_steps():
    _, d = run("high", 4, critical=lambda t: 50 <= t < 60)
    assert not d[50:60].any()
    assert d[40:50].any()


def test_phase_decay_reduces_noise_near_completion():
    rms_mid, rms_end = [], []
    for seed in range(30):
        _, d = run("high", seed, steps=400)
        rms_mid.append(np.sqrt(np.mean(d[100:200, :6] ** 2)))
        rms_end.append(np.sqrt(np.mean(d[390:, :6] ** 2)))
    assert np.mean(rms_end) < 0.3 * np.mean(rms_mid)
    n = TeleopNoise(REGIMES["high"], SCALE, 0)
    assert n.phase_scale(0.0) == 1.0 and 0 < n.phase_scale(1.0) <= 0.05 + 1e-12


def test_signal_dependent_scale_makes_fast_motion_noisier():
    def rms(action):
        return np.mean([np.sqrt(np.mean(run("low", s, action=action)[1][:150, :6] ** 2)) for s in range(20)])

    assert rms(SCALE * 0.9) > 1.5 * rms(np.zeros(7))


def test_high_regime_is_noisier_and_drift_is_correlated():
    _, lo = run("low", 1, steps=300)
    _, hi = run("high", 1, steps=300)
    assert np.std(hi[:200, :6]) > np.std(lo[:200, :6])
    x = hi[:200, 0]
    assert np.corrcoef(x[:-1], x[1:])[0, 1] > 0.3  # AR(1): neighbouring ticks agree


def test_unknown_regime_names_choices():
    with pytest.raises(ValueError, match="none, low, high"):
        noise_regime("medium")


def test_noise_power_sits_above_the_lowest_coefficients():
    # drift is correlated, but the spectrum of the perturbation is far flatter than smooth motion
    _, d = run("low", 5, steps=256)
    c = dct(d[:64, :6][None])[0]
    assert np.sum(c[8:] ** 2) / np.sum(c**2) > 0.2


def reference(regime, scale, seed, actions, progress, critical, lambda_floor=0.05):
    """The module docstring's equation, written out tick by tick (same variates, same order)."""
    rng = np.random.default_rng(seed)
    dims = np.arange(len(scale) - 1)
    p = EpisodeNoise.sample(REGIMES[regime], dims.size, rng)
    j = p.burst_starts.size
    n, left, fired = np.zeros(dims.size), np.zeros(j, dtype=int), np.zeros(j, dtype=bool)
    out = []
    for a, prog, crit in zip(actions, progress, critical, strict=True):
        eps = rng.normal(0.0, p.sigma, size=dims.size)
        burst = rng.normal(0.0, p.sigma_b, size=(j, dims.size))
        n = p.rho * n + eps
        for i in range(j):
            if not fired[i] and prog >= p.burst_starts[i]:
                left[i], fired[i] = p.burst_lens[i], True
        in_burst = left > 0
        left[in_burst] -= 1
        lam = min(1.0, max(lambda_floor, (1.0 - prog) / p.decay_window))
        u = a[dims] / scale[dims]
        drift = (p.s0 + p.k * np.abs(u)) * n
        delta = lam * (0.0 if crit else 1.0) * (drift + sum(burst[i] for i in range(j) if in_burst[i]))
        executed = np.array(a, dtype=float)
        executed[dims] += np.clip(delta, -p.clip, p.clip) * scale[dims]
        out.append(executed)
    return p, np.array(out)


def seed_with_bursts(regime="high", at_least=3):
    for seed in range(100):
        if TeleopNoise(REGIMES[regime], SCALE, seed).params.burst_starts.size >= at_least:
            return seed
    raise AssertionError("no seed with enough bursts")


@pytest.mark.parametrize("regime", ["low", "high"])
def test_executed_actions_follow_the_documented_equation_exactly(regime):
    seed = seed_with_bursts(regime)
    steps = 120
    rng = np.random.default_rng(99)
    actions = rng.uniform(-1, 1, size=(steps, 7)) * SCALE  # moving, so the k|a| term matters
    progress = np.arange(steps) / steps
    critical = [30 <= t < 36 for t in range(steps)]
    noise = TeleopNoise(REGIMES[regime], SCALE, seed)
    got = []
    for a, prog, crit in zip(actions, progress, critical, strict=True):
        got.append(noise(a, prog, crit))
        assert np.array_equal(noise.last_perturbation, got[-1] - a)
    p, want = reference(regime, SCALE, seed, actions, progress, critical)
    assert p.burst_starts.size >= 3 and p.to_json() == noise.params.to_json()
    np.testing.assert_allclose(np.array(got), want, rtol=0, atol=1e-12)
    assert noise.t == steps


def test_mask_also_covers_burst_noise():
    """A burst that falls on critical steps is masked too (not just the drift)."""
    for seed in range(200):
        noise = TeleopNoise(REGIMES["high"], SCALE, seed)
        p = noise.params
        if p.burst_starts.size and p.burst_lens[0] >= 3 and 0.2 < p.burst_starts[0] < 0.6:
            break
    steps = 200
    first = int(np.ceil(p.burst_starts[0] * steps))  # the tick the first burst starts
    window = range(first, first + int(p.burst_lens[0]))
    _, masked = run("high", seed, steps=steps, critical=lambda t: t in window)
    _, free = run("high", seed, steps=steps)
    assert not masked[first : first + int(p.burst_lens[0])].any()
    assert free[first : first + int(p.burst_lens[0]), :6].any()
    np.testing.assert_array_equal(masked[: first - 1], free[: first - 1])  # same stream elsewhere


def test_a_burst_starts_on_the_tick_progress_reaches_its_start_and_lasts_its_length():
    noise = TeleopNoise(REGIMES["low"], SCALE, 0)
    p = noise.params
    noise.params = EpisodeNoise(
        p.regime, rho=0.0, sigma=0.0, k=0.0, sigma_b=0.1, decay_window=1.0, s0=np.zeros(6),
        clip=np.full(6, 10.0), burst_starts=np.array([0.5]), burst_lens=np.array([3]),
    )  # fmt: skip
    noise._burst_left = np.zeros(1, dtype=np.int64)
    noise._burst_fired = np.zeros(1, dtype=bool)
    prog = [0.4, 0.45, 0.5, 0.5, 0.55, 0.6, 0.65, 0.7]
    moved = [bool(noise(np.zeros(7), x, False).any()) for x in prog]
    assert moved == [False, False, True, True, True, False, False, False]  # once, 3 ticks, from 0.5


def test_sampled_ranges_are_used_from_end_to_end():
    for name in ("low", "high"):
        r = REGIMES[name]
        ps = [TeleopNoise(r, SCALE, s).params for s in range(60)]
        counts = [p.burst_starts.size for p in ps]
        assert (min(counts), max(counts)) == r.n_bursts
        lens = np.concatenate([p.burst_lens for p in ps])
        assert (lens.min(), lens.max()) == r.burst_len
        starts = np.concatenate([p.burst_starts for p in ps])
        assert starts.min() >= 0.05 and starts.max() <= 0.95 and starts.max() > 0.8 and starts.min() < 0.2
        assert all(np.all(np.diff(p.burst_starts) >= 0) for p in ps)  # in task order
        for attr in ("rho", "sigma", "k", "sigma_b", "decay_window"):
            values = np.array([getattr(p, attr) for p in ps])
            lo, hi = getattr(r, attr)
            assert values.min() < lo + 0.25 * (hi - lo) and values.max() > hi - 0.25 * (hi - lo), attr
        for attr in ("s0", "clip"):
            values = np.stack([getattr(p, attr) for p in ps])
            assert values.shape == (60, 6) and values.dtype == np.float64
            lo, hi = getattr(r, attr)
            assert values.min() < lo + 0.25 * (hi - lo) and values.max() > hi - 0.25 * (hi - lo), attr
        assert all(p.regime == name for p in ps)


def test_episode_parameters_serialize_to_plain_json():
    p = TeleopNoise(REGIMES["high"], SCALE, seed_with_bursts()).params
    d = p.to_json()
    assert json.loads(json.dumps(d)) == d
    assert set(d) == {"regime", "rho", "sigma", "k", "sigma_b", "decay_window", "s0", "clip",
                      "burst_starts", "burst_lens"}  # fmt: skip
    assert d["regime"] == "high" and d["rho"] == p.rho and d["sigma"] == p.sigma and d["k"] == p.k
    assert d["sigma_b"] == p.sigma_b and d["decay_window"] == p.decay_window
    assert d["s0"] == list(p.s0) and d["clip"] == list(p.clip) and d["burst_starts"] == list(p.burst_starts)
    assert d["burst_lens"] == [int(x) for x in p.burst_lens] and all(type(x) is int for x in d["burst_lens"])


def test_none_regime_is_identity_with_zero_phase_and_zero_perturbation():
    noise = TeleopNoise(None, SCALE, 0)
    noise.last_perturbation[:] = 1.0
    a = np.full(7, 0.3)
    out = noise(a, 0.5, False)
    assert out is not a and np.array_equal(out, a) and not noise.last_perturbation.any()
    assert noise.phase_scale(0.0) == 0.0 and noise.params is None and noise.t == 1


def test_inputs_are_float64_and_custom_dims_are_honoured():
    noise = TeleopNoise(REGIMES["high"], SCALE.astype(np.float32), 3, dims=[0, 1, 2])
    assert noise.scale.dtype == np.float64 and noise.params.s0.shape == (3,)
    outs = np.array([noise(np.zeros(7, dtype=np.int64), t / 100, False) for t in range(100)])
    assert outs.dtype == np.float64 and outs[:, :3].any() and not outs[:, 3:].any()
    ref = TeleopNoise(REGIMES["high"], SCALE, 3, dims=(0, 1, 2))
    np.testing.assert_array_equal(outs, [ref(np.zeros(7), t / 100, False) for t in range(100)])
    assert noise.t == 100


@pytest.mark.parametrize(
    ("scale", "dims", "match"),
    [
        (np.ones((2, 7)), None, r"^scale must be a 1-D array of positive action limits$"),
        (np.array([1.0, -1.0, 1.0]), None, r"^scale must be a 1-D array of positive action limits$"),
        (np.array([1.0, 0.0, 1.0]), None, r"^scale must be a 1-D array of positive action limits$"),
        (np.ones(7), [-1], r"noise dims \[-1\] out of range for action dim 7"),
        (np.ones(7), [7], r"noise dims \[7\] out of range for action dim 7"),
        (np.ones(7), [0, 9], r"noise dims \[0, 9\] out of range"),
    ],
)
def test_bad_scale_or_dims_are_refused(scale, dims, match):
    with pytest.raises(ValueError, match=match):
        TeleopNoise(REGIMES["low"], scale, 0, dims=dims)
