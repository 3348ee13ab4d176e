"""The paper's frequency-split heuristic on spectra with known answers."""

import json

import numpy as np
import pytest

from csp_core.split_selection import DEFAULT_SNAP_VALUES, episode_chunks, mean_power_spectrum, select_split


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


def test_elbow_is_the_bend_from_steep_to_gentle_decay_not_the_deepest_point():
    # steep (-2 per step) for 6 coefficients, then a gentle (-0.5 per step) tail: the bend is at 5
    log_p = np.concatenate([-2.0 * np.arange(6), -10.0 - 0.5 * np.arange(1, 11)])
    r = select_split(np.exp(log_p), alpha=0.5)
    assert (r.elbow, r.split) == (6, 6)


def test_elbow_range_is_inclusive_clamped_and_honoured():
    # two steep-to-gentle bends: a sharp one at index 1, a milder one at index 6 (K=16)
    log_p = np.array([0.0, -6.0, -6.2, -6.4, -8.4, -10.4, -12.4] + [-12.6 - 0.2 * i for i in range(9)])
    p = np.exp(log_p)
    assert select_split(p, alpha=0.5).elbow == 2  # the default range starts at index 1
    assert select_split(p, alpha=0.5, elbow_range=(1, 14)).elbow == 2
    assert select_split(p, alpha=0.5, elbow_range=(0, 100)).elbow == 2  # clamped to [1, K-2]
    assert select_split(p, alpha=0.5, elbow_range=(3, 14)).elbow == 7  # index 1 excluded
    assert select_split(p, alpha=0.5, elbow_range=(6, 6)).elbow == 7  # a single index is a range
    assert select_split(p, alpha=0.5, elbow_range=(2, 6)).elbow == 7  # hi is included
    with pytest.raises(ValueError, match=r"empty elbow range \[9, 8\] for K=16"):
        select_split(p, elbow_range=(9, 8))
    assert select_split(p, alpha=0.5).split == 2
    assert select_split(p, alpha=0.5, snap=(0, 9)).split == 9  # 0 is never a split, however near


def test_elbow_at_the_last_searchable_index():
    # steep all the way, flat only between the last two coefficients: the bend is at K-2
    log_p = np.concatenate([-1.0 * np.arange(15), [-14.0]])
    r = select_split(np.exp(log_p), alpha=0.5)
    assert r.elbow == 15 and r.split == 15


def test_exact_zeros_in_the_spectrum_do_not_poison_the_elbow():
    # a constant action dim gives exactly zero power above DC; eps keeps log finite
    p = np.concatenate([np.exp(-2.0 * np.arange(6)), np.zeros(10)])
    r = select_split(p, alpha=0.5)
    assert r.elbow == 7  # the cliff into the zeros: log(0 + eps) is a steep fall at index 6
    assert np.isfinite(r.cumulative_energy).all()


def test_split_never_reaches_k_even_when_alpha_needs_every_coefficient():
    p = np.ones(16)  # white: alpha = 1 needs all 16 coefficients
    r = select_split(p, alpha=1.0)
    assert r.energy_cutoff == 16 and r.split == 15


def test_result_records_what_the_decision_was_made_on():
    p = [50, 30, 10, 5, 3, 1, 0.5, 0.5]
    r = select_split(p, alpha=0.9)
    assert r.chunk == 8 and r.alpha == 0.9 and r.power.dtype == np.float64
    np.testing.assert_array_equal(r.power, p)
    np.testing.assert_allclose(r.cumulative_energy, np.cumsum(p) / 100.0)
    d = r.to_json()
    assert json.loads(json.dumps(d)) == d  # plain JSON: the CLI writes it as is
    assert d["power"] == [float(x) for x in p] and d["cumulative_energy"][2] == pytest.approx(0.9)
    assert d["smoothed"] == d["power"] and d["split"] == r.split and d["chunk"] == 8
    assert isinstance(select_split([4, 2, 1, 1]).power[0], np.float64)


def test_smoothing_is_an_edge_padded_moving_average():
    p = np.array([6.0, 0.0, 6.0, 0.0, 6.0, 0.0])
    np.testing.assert_allclose(select_split(p, smooth=3).smoothed, [4, 4, 2, 4, 2, 2])
    np.testing.assert_allclose(select_split(p, smooth=5).smoothed, [4.8, 3.6, 3.6, 2.4, 2.4, 1.2])
    for no_op in (0, 1):
        np.testing.assert_array_equal(select_split(p, smooth=no_op).smoothed, p)
    # the decisions are made on the smoothed spectrum: --smooth changes the split
    rough = np.array([10.0, 0.1, 10.0, 0.1, 10.0, 0.1, 10.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    assert select_split(rough, smooth=1).elbow != select_split(rough, smooth=3).elbow


def test_snap_takes_the_nearest_allowed_value_below_k_larger_on_a_tie():
    p = np.concatenate([np.exp(-2.0 * np.arange(6)), np.full(10, np.exp(-10.4))])  # split 6, K=16
    assert select_split(p, alpha=0.5).split == 6
    assert select_split(p, alpha=0.5, snap=(4, 8)).split == 8  # tie: more coarse capacity
    assert select_split(p, alpha=0.5, snap=(5, 8)).split == 5
    assert select_split(p, alpha=0.5, snap=(0, 9)).split == 9  # 0 is not a split
    assert select_split(p, alpha=0.5, snap=(1, 12)).split == 1  # 1 is
    assert select_split(p, alpha=0.5, snap=(16, 32)).split == 6  # nothing below K: unsnapped
    assert select_split(p, alpha=0.5, snap=DEFAULT_SNAP_VALUES).split == 8


def test_bad_spectra_and_alphas_are_refused_with_the_reason():
    ok = np.array([1.0, 0.5, 0.25])
    assert select_split(ok).chunk == 3  # K = 3 is the smallest spectrum with a second difference
    for bad in (np.ones(2), np.ones((3, 3))):
        with pytest.raises(ValueError, match=r"power spectrum must be 1-D with K >= 3, got shape"):
            select_split(bad)
    for alpha in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\]"):
            select_split(ok, alpha=alpha)
    assert select_split(ok, alpha=1.0).energy_cutoff == 3
    for bad in ([1.0, np.nan, 0.5], [1.0, -0.5, 0.5], [1.0, np.inf, 0.5]):
        with pytest.raises(ValueError, match=r"^power spectrum must be finite and non-negative$"):
            select_split(np.array(bad))
    assert select_split(np.array([1.0, 0.0, 0.0])).energy_cutoff == 1  # zeros are fine
    with pytest.raises(ValueError, match=r"^power spectrum is all zero: the actions are constant$"):
        select_split(np.zeros(5))
    assert select_split(np.array([0.08, 0.01, 0.01])).energy_cutoff == 2  # total < 1 is fine


def test_mean_power_is_the_mean_squared_orthonormal_coefficient():
    k = 16
    t = np.arange(k)
    unit = np.cos(np.pi / k * (t + 0.5) * 3)  # DCT coefficient 3 of this chunk is sqrt(K / 2)
    chunks = np.stack([unit, 2 * unit])[:, :, None].astype(np.float32)
    p = mean_power_spectrum(chunks)
    assert p.dtype == np.float64
    assert p[3] == pytest.approx((8.0 + 32.0) / 2, rel=1e-6)  # mean over chunks of |c_3|^2
    assert mean_power_spectrum(np.ones((1, 4, 2), dtype=np.int64))[0] == pytest.approx(4.0)


def test_episode_chunks_cuts_every_full_window_from_the_start():
    ep = np.arange(40 * 2).reshape(40, 2)  # integer actions come back as float64
    chunks = episode_chunks([ep], 16)
    assert chunks.dtype == np.float64 and chunks.shape == (2, 16, 2)
    np.testing.assert_array_equal(chunks[0], ep[:16])
    np.testing.assert_array_equal(chunks[1], ep[16:32])
    dense = episode_chunks([ep[:20]], 16, stride=1)
    assert dense.shape == (5, 16, 2)  # starts 0..4: the window ending at the last step is used
    np.testing.assert_array_equal(dense[-1], ep[4:20])
    assert episode_chunks([ep], 2).shape == (20, 2, 2)  # K = 2 is the shortest chunk
    np.testing.assert_array_equal(episode_chunks([ep], 4, dims=[1])[0, :, 0], ep[:4, 1])
    with pytest.raises(ValueError, match="chunk length K must be >= 2, got 1"):
        episode_chunks([ep], 1)
    with pytest.raises(ValueError, match="stride must be >= 1, got 0"):
        episode_chunks([ep], 4, stride=0)
    with pytest.raises(ValueError, match=r"longer than every episode \(longest has 40 steps\)"):
        episode_chunks([ep], 64)
    with pytest.raises(ValueError, match=r"\(longest has 0 steps\)"):
        episode_chunks([np.zeros((0, 2))], 4)


# -- named rules (issue 13 item 2) --------------------------------------------------------
from csp_core.split_selection import AUTO_RULE, NAMED_RULES, parse_rule  # noqa: E402


def _low_pass_with_white_floor(k: int, band: int, floor: float = 0.05) -> np.ndarray:
    """A flat pass band of ``band`` coefficients (power 1) on a white-noise floor."""
    return np.where(np.arange(k) < band, 1.0, 0.0) + floor


@pytest.mark.parametrize(("k", "band"), [(16, 4), (64, 8)])
def test_denoised_energy_finds_the_band_edge_where_paper_overshoots(k, band):
    p = _low_pass_with_white_floor(k, band)
    paper = select_split(p, rule="paper")
    den = select_split(p, rule="energy_denoised")
    assert den.noise_floor == pytest.approx(0.05)
    assert den.noise_top == max(2, k // 8)
    assert (
        den.split == den.denoised_cutoff == band
    )  # floor removed: 90 % of a flat band of 4 or 8 needs all of it
    assert paper.split > band  # the floor's share of the energy drags the plain cutoff into the noise
    assert paper.split == max(paper.energy_cutoff, paper.elbow)
    # K=16: total 4.8, 90 % = 4.32 -> 4 band coefficients (4.2) + 3 floor ones (0.15) = 7
    if k == 16:
        assert paper.energy_cutoff == 7
    # the same ingredients are reported whatever the rule
    assert (den.energy_cutoff, den.elbow, den.denoised_cutoff) == (
        paper.energy_cutoff,
        paper.elbow,
        paper.denoised_cutoff,
    )


def test_denoised_rule_on_sampled_chunks_of_a_low_pass_signal_plus_white_noise():
    rng = np.random.default_rng(0)
    k, n = 16, 3000
    t = np.arange(k)
    basis = np.stack([np.cos(np.pi / k * (t + 0.5) * f) for f in range(4)])  # DCT-II frequencies 0..3
    chunks = (rng.normal(size=(n, 4)) @ basis)[:, :, None] + 0.35 * rng.normal(size=(n, k, 1))
    p = mean_power_spectrum(chunks)
    assert select_split(p, rule="energy_denoised").split == 4
    assert select_split(p, rule="paper").split > 4


def test_single_ingredient_rules_and_fractions():
    log_p = np.concatenate([-2.0 * np.arange(6), np.full(10, -10.4)])
    p = np.exp(log_p)
    full = select_split(p, alpha=0.5)
    assert select_split(p, alpha=0.5, rule="elbow").split == full.elbow == 6
    assert select_split(p, alpha=0.5, rule="energy").split == full.energy_cutoff == 1
    assert select_split(p, alpha=0.5, rule="paper").split == full.split == 6
    assert select_split(p, rule="frac:0.25").split == 4
    assert select_split(p, rule="frac:0.375").split == 6
    assert select_split(np.exp(np.zeros(64) - np.arange(64)), rule="frac:0.125").split == 8
    assert select_split(p, rule="frac:0.01").split == 1  # clipped to [1, K-1]
    assert select_split(p, rule="frac:0.99").split == 15
    assert select_split(p, rule="auto").rule == AUTO_RULE


def test_flat_spectrum_has_nothing_above_the_floor():
    r = select_split(np.ones(16), rule="energy_denoised")
    assert (r.denoised_cutoff, r.split, r.noise_floor) == (1, 1, 1.0)
    with pytest.raises(ValueError, match="noise_top"):
        select_split(np.ones(16), noise_top=16)


def test_parse_rule_names_and_errors():
    assert parse_rule("auto") == AUTO_RULE
    assert AUTO_RULE in NAMED_RULES
    for name in NAMED_RULES:
        assert parse_rule(name) == name
    assert parse_rule("frac:0.250") == "frac:0.25"
    for bad in ("frac:0", "frac:1", "frac:x", "frac:", "median", ""):
        with pytest.raises(ValueError):
            parse_rule(bad)
    assert select_split([4.0, 2.0, 1.0, 1.0]).rule == "paper"  # the default is the paper's rule
    assert "rule" in select_split([4.0, 2.0, 1.0, 1.0]).to_json()


def test_rule_names_parse_to_one_canonical_form_and_refusals_say_what_is_allowed():
    from csp_core.split_selection import parse_rule

    assert parse_rule("auto") == "paper" and parse_rule(" energy_denoised ") == "energy_denoised"
    assert parse_rule("frac:5e-1") == "frac:0.5"
    for bad in ("frac:abc", "frac:1.5", "frac:0"):
        with pytest.raises(ValueError, match=r"frac:F needs 0 < F < 1"):
            parse_rule(bad)
    with pytest.raises(ValueError) as info:
        parse_rule("bogus")
    assert (
        str(info.value)
        == "unknown split rule 'bogus': use auto, paper, energy, elbow, energy_denoised or frac:F"
    )


def test_the_result_names_the_rule_that_chose_and_fractions_round_to_coefficients():
    from csp_core.split_selection import select_split

    power = 1.0 / (1.0 + np.arange(16.0)) ** 3 + 1e-4
    res = select_split(power, rule="energy_denoised")
    assert res.rule == "energy_denoised" and res.to_json()["rule"] == "energy_denoised"
    assert select_split(power, rule="frac:5e-1").split == 8


def test_denoised_cutoff_ignores_coefficients_below_the_floor():
    """Coefficients under the noise floor count as zero, not as negative energy that would
    cancel the band: [5, 5, 0, 0 | 3, 3] has floor 3 and a clean band of two equal
    coefficients, so 90% of the clean energy needs both."""
    r = select_split(np.array([5.0, 5.0, 0.0, 0.0, 3.0, 3.0]), rule="energy_denoised", noise_top=2)
    assert (r.noise_floor, r.denoised_cutoff, r.split) == (3.0, 2, 2)


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 1.0, 1e6])
def test_denoised_cutoff_does_not_depend_on_the_units_of_the_actions(scale):
    """Metres or millimetres, radians or degrees: scaling the spectrum changes no rule."""
    p = np.array([4.0, 2.0, 1.0, 0.5, 0.1, 0.1, 0.1, 0.1])
    ref = select_split(p, rule="energy_denoised")
    r = select_split(scale * p, rule="energy_denoised")
    assert (r.denoised_cutoff, r.energy_cutoff, r.elbow) == (
        ref.denoised_cutoff,
        ref.energy_cutoff,
        ref.elbow,
    )
    assert ref.denoised_cutoff == 3  # clean [3.9, 1.9, 0.9, 0.4]: 94% in three


def test_denoised_cutoff_stops_where_the_clean_energy_reaches_alpha_exactly():
    """[9, 1, 0, ...] with a zero floor: the first coefficient holds exactly 90%, enough."""
    r = select_split(np.array([9.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), rule="energy_denoised", alpha=0.9)
    assert (r.noise_floor, r.denoised_cutoff) == (0.0, 1)


def test_a_flat_spectrum_gives_the_smallest_split_without_a_numpy_warning():
    """Nothing above the noise floor: split 1, and no 0/0 'invalid value' warning on stderr."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = select_split(np.full(16, 0.3), rule="energy_denoised")
    assert (r.denoised_cutoff, r.split) == (1, 1)
