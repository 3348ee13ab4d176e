"""Teleoperation noise: the appendix ranges, reproducibility, and the documented choices."""

import numpy as np
import pytest

from csp_core.noise import REGIMES, TeleopNoise, noise_regime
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
