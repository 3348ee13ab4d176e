"""Chunk merges: replace, crossfade, ACT ensemble, spectral (coefficient-space) merge."""

import numpy as np
import pytest

from csp_client.merges import CrossfadeMerge, EnsembleMerge, ReplaceMerge, SpectralMerge, make_merge
from csp_core.spectral import dct, idct

A = 7


def _run(merge, prefix, old, new, w_old=None):
    out = np.zeros_like(new)
    w_out = np.zeros(new.shape[0])
    w_old = np.ones(old.shape[0]) if w_old is None else w_old
    merge.merge(prefix, old, new, out, w_old, w_out)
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
        prefix, old, new, out, np.ones(old.shape[0]), np.zeros(new.shape[0]), head=head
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
