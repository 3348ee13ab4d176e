"""The paper's frequency-split heuristic on spectra with known answers."""

import numpy as np
import pytest

from csp_core.split_selection import episode_chunks, mean_power_spectrum, select_split


def test_energy_cutoff_counts_the_coefficients_needed_for_alpha():
    power = np.array([50.0, 30.0, 10.0, 5.0, 3.0, 1.0, 0.5, 0.5])  # sums to 100
    r = select_split(power, alpha=0.9)
    assert r.energy_cutoff == 3  # 50 + 30 + 10 = 90 %
    assert select_split(power, alpha=0.95).energy_cutoff == 4


def test_elbow_finds_the_end_of_the_steep_decay():
    # log-power falls by 2 per step for 6 steps, then a flat noise floor
    log_p = np.concatenate([-2.0 * np.arange(6), np.full(10, -10.4)])
    r = select_split(np.exp(log_p), alpha=0.5, elbow_range=(1, 14))
    assert r.elbow == 6  # indices 0..5 are the structured part
    assert r.energy_cutoff == 1
    assert r.split == 6  # max of the two


def test_split_is_max_of_energy_and_elbow_and_snaps():
    log_p = np.concatenate([-1.0 * np.arange(3), np.full(13, -2.5)])
    r = select_split(np.exp(log_p), alpha=0.9)
    assert r.split == max(r.energy_cutoff, r.elbow)
    snapped = select_split(np.exp(log_p), alpha=0.9, snap=(4, 8, 16, 24, 32))
    assert snapped.split in (4, 8)
    assert abs(snapped.split - r.split) == min(abs(v - r.split) for v in (4, 8))


def test_smoothing_keeps_length_and_rejects_even_windows():
    p = np.array([5.0, 1.0, 5.0, 1.0, 5.0, 1.0])
    assert select_split(p, smooth=3).smoothed.shape == (6,)
    with pytest.raises(ValueError, match="odd"):
        select_split(p, smooth=2)


def test_mean_power_of_pure_cosine_is_concentrated_at_its_frequency():
    k = 16
    t = np.arange(k)
    chunk = np.cos(np.pi / k * (t + 0.5) * 3)[None, :, None]
    p = mean_power_spectrum(chunk)
    assert int(np.argmax(p)) == 3
    assert p[3] / p.sum() > 0.999


def test_episode_chunks_uses_full_chunks_and_rejects_short_data():
    eps = [np.zeros((40, 7)), np.zeros((10, 7))]
    assert episode_chunks(eps, 16, dims=range(6)).shape == (2, 16, 6)
    with pytest.raises(ValueError, match="longer than every episode"):
        episode_chunks(eps, 64)
