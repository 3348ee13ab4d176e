"""Chunk merges: replace, crossfade, ACT ensemble, spectral (coefficient-space) merge."""

import numpy as np
import pytest

from csp_client.merges import (
    CrossfadeMerge,
    EnsembleMerge,
    Junction,
    ReplaceMerge,
    SpectralMerge,
    make_merge,
)
from csp_core.spectral import dct, idct

A = 7


def junction(prefix, old, new, out, w_old, w_out, head=None):
    """The scheduler's aligned inputs; no ``head``: the new chunk predicted no executed tick."""
    head = np.zeros((0, new.shape[1])) if head is None else head
    return Junction(prefix=prefix, head=head, old=old, weights_old=w_old, new=new, out=out, weights_out=w_out)


def _run(merge, prefix, old, new, w_old=None):
    out = np.zeros_like(new)
    w_out = np.zeros(new.shape[0])
    w_old = np.ones(old.shape[0]) if w_old is None else w_old
    merge.merge(junction(prefix, old, new, out, w_old, w_out))
    return out, w_out


def _chunks(p=3, n=9, m=13, seed=0):
    rng = np.random.default_rng(seed)
    prefix = rng.normal(size=(p, A))
    old = rng.normal(size=(n, A))
    new = rng.normal(size=(m, A))
    return prefix, old, new


def test_replace_takes_the_new_chunk():
    prefix, old, new = _chunks()
    out, w = _run(ReplaceMerge(), prefix, old, new)
    np.testing.assert_array_equal(out, new)
    assert np.all(w == 1)


def test_crossfade_ramps_from_old_to_new_over_the_overlap():
    prefix, old, new = _chunks()
    out, _ = _run(CrossfadeMerge(), prefix, old, new)
    n = old.shape[0]
    alpha = np.arange(1, n + 1) / (n + 1)
    np.testing.assert_allclose(out[:n], (1 - alpha)[:, None] * old + alpha[:, None] * new[:n])
    np.testing.assert_array_equal(out[n:], new[n:])
    out2, _ = _run(CrossfadeMerge(width=2), prefix, old, new)
    np.testing.assert_array_equal(out2[2:], new[2:])


def test_ensemble_averages_every_prediction_of_a_tick():
    ens = EnsembleMerge(m=0.0)
    a, b, c = (np.full((4, A), v) for v in (1.0, 2.0, 6.0))
    out, w = _run(ens, np.zeros((0, A)), a, b, np.ones(4))
    np.testing.assert_allclose(out, 1.5)
    out, w = _run(ens, np.zeros((0, A)), out, c, w)
    np.testing.assert_allclose(out, 3.0)  # (1 + 2 + 6) / 3
    np.testing.assert_allclose(w, 3.0)


def test_ensemble_weighs_older_predictions_more_with_positive_m():
    ens = EnsembleMerge(m=1.0)
    old, new = np.zeros((2, A)), np.ones((2, A))
    out, w = _run(ens, np.zeros((0, A)), old, new, np.ones(2))
    q = np.exp(-1.0)
    np.testing.assert_allclose(out, q / (1 + q))  # weights 1 (old) and e^-1 (new)
    np.testing.assert_allclose(w, 1 + q)


def _spectral(prefix, old, new, head, split=4, high_gain=0.0):
    out = np.zeros_like(new)
    SpectralMerge(range(6), split=split, high_gain=high_gain).merge(
        junction(prefix, old, new, out, np.ones(old.shape[0]), np.zeros(new.shape[0]), head=head)
    )
    return out


def test_spectral_merge_is_new_plus_the_low_passed_correction():
    prefix, old, new = _chunks(p=3, n=9, m=13)
    head = np.random.default_rng(5).normal(size=(3, A))
    out = _spectral(prefix, old, new, head)
    k, p, n, d = 16, 3, 9, slice(0, 6)
    e = np.zeros((k, 6))
    e[:p] = prefix[:, d] - head[:, d]
    fade = 0.5 * (1 + np.cos(np.pi * np.arange(1, n + 1) / (n + 1)))
    e[p : p + n] = fade[:, None] * (old[:, d] - new[:n, d])
    w = np.exp(-0.5 * (np.arange(k) / 4) ** 2)
    np.testing.assert_allclose(out[:, d], new[:, d] + idct(w[:, None] * dct(e))[p:], atol=1e-12)
    np.testing.assert_array_equal(out[:, 6], new[:, 6])  # the gripper is not in the DCT: replaced
    # unfiltered (high_gain 1) it is a raised-cosine crossfade from the executed prefix on
    out1 = _spectral(prefix, old, new, head, high_gain=1.0)
    np.testing.assert_allclose(out1[:n, d], new[:n, d] + fade[:, None] * (old[:, d] - new[:n, d]), atol=1e-12)
    np.testing.assert_allclose(out1[n:], new[n:], atol=1e-12)


def test_spectral_merge_identities():
    prefix, old, new = _chunks()
    same = new.copy()
    same[: old.shape[0]] = old
    np.testing.assert_allclose(_spectral(prefix, old, same, prefix.copy()), same, atol=1e-12)
    np.testing.assert_array_equal(_spectral(prefix, np.zeros((0, A)), new, prefix), new)  # no overlap


@pytest.mark.parametrize("p", [1, 3, 6])
def test_spectral_merge_turns_smoothly_and_keeps_the_new_chunks_detail(p):
    """Executed and old plan at 0, new chunk at 1 with a sharp feature after the overlap."""
    n = 12 - p
    prefix, head, old = np.zeros((p, A)), np.ones((p, A)), np.zeros((n, A))
    new = np.ones((16 - p, A))
    new[n + 2, 0] = 3.0  # detail the new chunk has and the old plan never knew about
    out = _spectral(prefix, old, new, head)
    x = out[:, 0]
    assert x[0] < 0.25  # continues from what was executed, no jump...
    ramp = x[: n + 1]
    assert np.all(np.diff(ramp) >= -1e-6) and ramp.max() <= 1.0 + 1e-6  # ...monotonically, no overshoot
    assert x[n + 2] == pytest.approx(3.0, abs=0.02)  # the new chunk's own detail survives
    np.testing.assert_allclose(x[n + 3 :], 1.0, atol=0.02)
    replace = new[0, 0] - prefix[-1, 0]
    crossfade = 1.0 / (n + 1)
    assert abs(x[0] - prefix[-1, 0]) < replace and np.abs(np.diff(x[:n])).max() < 0.35 + crossfade


def test_make_merge_names_and_errors():
    for name in ("replace", "crossfade", "ensemble", "spectral"):
        assert make_merge(name, dims=range(6), split=4).name == name
    assert make_merge("spectral", dims=range(6), split=0, chunk=16).split == 4
    with pytest.raises(ValueError, match="unknown merge"):
        make_merge("average")
    with pytest.raises(ValueError):
        EnsembleMerge(m=-1)
    with pytest.raises(ValueError):
        SpectralMerge(range(6), split=4, high_gain=2.0)


# --- every merge: weights, one-tick and empty overlaps --------------------------------------------
@pytest.mark.parametrize("merge", [ReplaceMerge(), CrossfadeMerge(), CrossfadeMerge(width=2), EnsembleMerge(),
                                   SpectralMerge(range(6), split=2)], ids=lambda m: m.describe())  # fmt: skip
def test_no_overlap_gives_the_new_chunk_and_unit_weights(merge):
    prefix, _, new = _chunks()
    out = np.full_like(new, np.nan)
    w = np.full(new.shape[0], np.nan)
    merge.merge(junction(prefix, np.zeros((0, A)), new, out, np.zeros(0), w, head=prefix + 1.0))
    np.testing.assert_array_equal(out, new)  # nothing executed or planned to blend with
    assert np.all(w == 1.0)


def test_a_one_tick_overlap_is_blended():
    old, new = np.zeros((1, A)), np.ones((4, A))
    out, w = _run(CrossfadeMerge(), np.zeros((0, A)), old, new)
    np.testing.assert_allclose(out[:, 0], [0.5, 1, 1, 1])
    assert np.all(w == 1.0)
    out, w = _run(EnsembleMerge(m=0.0), np.zeros((0, A)), old, new)
    np.testing.assert_allclose(out[:, 0], [0.5, 1, 1, 1])
    np.testing.assert_allclose(w, [2, 1, 1, 1])
    out = _spectral(np.zeros((0, A)), old, new, np.zeros((0, A)), high_gain=1.0)
    np.testing.assert_allclose(out[:, 0], [0.5, 1, 1, 1], atol=1e-12)  # raised cosine at 1/2: 0.5


def test_crossfade_width_caps_the_ramp_and_a_short_overlap_caps_the_width():
    old, new = np.zeros((2, A)), np.ones((6, A))
    out, w = _run(CrossfadeMerge(width=5), np.zeros((0, A)), old, new)  # only 2 ticks overlap
    np.testing.assert_allclose(out[:, 0], [1 / 3, 2 / 3, 1, 1, 1, 1])
    out, _ = _run(CrossfadeMerge(width=1), np.zeros((0, A)), np.zeros((4, A)), new)
    np.testing.assert_allclose(out[:, 0], [0.5, 1, 1, 1, 1, 1])
    assert np.all(w == 1.0)


def test_ensemble_weights_stop_at_the_series_limit():
    """sum_i q^i < 1 / (1 - q): rounding may carry a sum past it; the next weight is then 0, not negative."""
    ens = EnsembleMerge(m=1.0)
    q = np.exp(-1.0)
    limit = 1.0 / (1.0 - q)
    old, new = np.zeros((2, A)), np.ones((2, A))
    out, w = _run(ens, np.zeros((0, A)), old, new, np.array([limit * (1 + 1e-9), limit - 1.0]))
    assert out[0, 0] == 0.0 and w[0] == pytest.approx(limit * (1 + 1e-9), rel=1e-15)  # weight 0: old only
    # below the limit the next weight is 1 - w_sum (1 - q): here 1 - q
    assert out[1, 0] == pytest.approx((1 - q) / (limit - 1.0 + 1 - q)) and w[1] == pytest.approx(limit - q)


# --- spectral: the prefix is optional, one dim is enough --------------------------------------
def test_spectral_without_a_matching_head_has_no_prefix_term():
    prefix, old, new = _chunks(p=3, n=9, m=13)
    want = _spectral(np.zeros((0, A)), old, new, np.zeros((0, A)))
    np.testing.assert_allclose(_spectral(prefix, old, new, None), want, atol=1e-12)
    np.testing.assert_allclose(_spectral(prefix, old, new, prefix[:2]), want, atol=1e-12)  # wrong length
    assert not np.allclose(_spectral(prefix, old, new, prefix + 1.0), want)  # a real head matters


def test_spectral_on_a_single_dim_leaves_the_others_to_the_new_chunk():
    prefix, old, new = _chunks(p=3, n=9, m=13)
    out = np.zeros_like(new)
    SpectralMerge([2], split=4, high_gain=1.0).merge(
        junction(prefix, old, new, out, np.ones(9), np.zeros(13), head=prefix)
    )
    fade = 0.5 * (1 + np.cos(np.pi * np.arange(1, 10) / 10))
    np.testing.assert_allclose(out[:9, 2], new[:9, 2] + fade * (old[:, 2] - new[:9, 2]), atol=1e-12)
    np.testing.assert_array_equal(np.delete(out, 2, axis=1), np.delete(new, 2, axis=1))


def test_spectral_filter_is_cached_per_window_length():
    m = SpectralMerge(range(6), split=2)
    h = m.filter_matrix(12)
    assert m.filter_matrix(12) is h and m.filter_matrix(13) is not h and h.shape == (12, 12)


# --- construction -------------------------------------------------------------------------------
def test_make_merge_passes_every_option_and_its_defaults():
    assert make_merge("crossfade", crossfade_width=3).width == 3
    assert make_merge("crossfade").width is None
    assert make_merge("ensemble").m == 0.01 and make_merge("ensemble", ensemble_m=0.5).m == 0.5
    sp = make_merge("spectral", dims=range(6))
    assert sp.split == 4 and sp.high_gain == 0.0  # no split in the spec: chunk 16 // 4
    assert make_merge("spectral", dims=range(6), high_gain=0.5).high_gain == 0.5
    assert make_merge("spectral", dims=range(6), split=3, chunk=16).split == 3  # the spec's split wins
    assert make_merge("spectral", dims=range(6), split=1, chunk=16).split == 1
    assert make_merge("spectral", dims=range(6), split=0, chunk=4).split == 1
    assert make_merge("spectral", dims=range(6), split=0, chunk=3).split == 1  # never below 1
    assert make_merge("spectral", dims=range(6), split=0, chunk=40).split == 10
    with pytest.raises(
        ValueError, match=r"^unknown merge 'average'; valid: replace, crossfade, ensemble, spectral$"
    ):
        make_merge("average")


def test_defaults_and_describe():
    assert EnsembleMerge().m == 0.01 and SpectralMerge(range(6), split=1).high_gain == 0.0
    assert CrossfadeMerge(width=1).width == 1
    assert CrossfadeMerge().describe() == "crossfade(width=overlap)"
    assert CrossfadeMerge(width=3).describe() == "crossfade(width=3)"
    assert EnsembleMerge(m=0.5).describe() == "ensemble(m=0.5)" and ReplaceMerge().describe() == "replace"
    assert SpectralMerge(range(6), split=2, high_gain=0.1).describe() == "spectral(split=2, high_gain=0.1)"


def test_constructor_errors():
    with pytest.raises(ValueError, match=r"^crossfade width must be >= 1$"):
        CrossfadeMerge(width=0)
    for bad in (-1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match=r"^ensemble m must be a finite number >= 0$"):
            EnsembleMerge(m=bad)
    with pytest.raises(ValueError, match=r"^spectral merge split must be >= 1$"):
        SpectralMerge(range(6), split=0)
    for bad in (-0.1, 1.1):
        with pytest.raises(ValueError, match=r"^spectral merge high_gain must be within \[0, 1\]$"):
            SpectralMerge(range(6), split=2, high_gain=bad)
