"""The DCT convention every part of the project relies on."""

import numpy as np
import pytest
import scipy.fft

from csp_core import spectral


@pytest.mark.parametrize("k", [1, 2, 7, 16, 64])
def test_dct_matches_scipy_ortho_and_round_trips(k):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(3, k, 5))
    c = spectral.dct(a)
    np.testing.assert_allclose(c, scipy.fft.dct(a, type=2, norm="ortho", axis=-2), atol=1e-12, rtol=0)
    np.testing.assert_allclose(spectral.idct(c), a, atol=1e-12, rtol=0)


def test_basis_is_orthonormal_and_preserves_squared_error():
    f = spectral.dct_basis(16)
    np.testing.assert_allclose(f @ f.T, np.eye(16), atol=1e-12)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 16, 6))
    assert np.isclose(np.sum((a - b) ** 2), np.sum((spectral.dct(a) - spectral.dct(b)) ** 2))


def test_float32_input_stays_float32():
    a = np.ones((16, 6), dtype=np.float32)
    assert spectral.dct(a).dtype == np.float32
    assert spectral.idct(spectral.dct(a)).dtype == np.float32


def test_split_and_merge_are_inverse():
    c = np.arange(16 * 2, dtype=float).reshape(16, 2)
    low, high = spectral.split_coefficients(c, 5)
    assert low.shape == (5, 2) and high.shape == (11, 2)
    np.testing.assert_array_equal(spectral.merge_coefficients(low, high), c)
    coarse = spectral.merge_coefficients(low, None, k=16)
    np.testing.assert_array_equal(coarse[:5], low)
    assert not coarse[5:].any()
    with pytest.raises(ValueError, match="split"):
        spectral.split_coefficients(c, 16)


def test_truncate_high_zeroes_only_the_highest_coefficients_of_the_chosen_dims():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(16, 3))
    out = spectral.truncate_high(a, 4, dims=[0, 1])
    c = spectral.dct(out)
    assert np.allclose(c[12:, :2], 0.0)
    np.testing.assert_allclose(c[:12, :2], spectral.dct(a)[:12, :2], atol=1e-12)
    np.testing.assert_array_equal(out[:, 2], a[:, 2])  # gripper channel untouched
    np.testing.assert_array_equal(spectral.truncate_high(a, 0), a)
    dc_only = spectral.truncate_high(a, 15)
    np.testing.assert_allclose(dc_only, np.broadcast_to(a.mean(axis=0), a.shape), atol=1e-12)


def test_cosine_series_interpolates_through_the_samples():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(16, 2))
    c = spectral.dct(a)
    np.testing.assert_allclose(spectral.cosine_series(c, np.arange(16)), a, atol=1e-12)
    # a pure low-frequency cosine is reproduced between the ticks too
    k = 16
    t = np.arange(k)
    smooth = np.cos(np.pi / k * (t + 0.5) * 2)[:, None]
    mid = spectral.cosine_series(spectral.dct(smooth), 3.5)
    assert np.isclose(mid[0], np.cos(np.pi / k * 4.0 * 2))


def test_chunk_actions_pads_by_repeating_the_last_action():
    a = np.arange(10, dtype=float).reshape(5, 2)
    chunk = spectral.chunk_actions(a, 4, start=3)
    np.testing.assert_array_equal(chunk, a[[3, 4, 4, 4]])


def test_float32_inverse_is_the_transpose_of_the_float32_basis():
    """The float32 path (the server's decode, the client's merges) inverts like float64 does."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(2, 16, 6)).astype(np.float32)
    c = spectral.dct(a)
    np.testing.assert_allclose(c, spectral.dct(a.astype(np.float64)), atol=1e-5)
    back = spectral.idct(c)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, a, atol=1e-5)
    np.testing.assert_allclose(spectral.idct(c), spectral.idct(c.astype(np.float64)), atol=1e-5)
    f32 = spectral.dct_basis(16, np.float32)
    assert f32.dtype == np.float32 and not f32.flags.writeable
    np.testing.assert_allclose(f32, spectral.dct_basis(16), atol=1e-7)


def test_shape_and_range_errors_say_what_was_expected():
    with pytest.raises(ValueError, match="chunk length must be >= 1, got 0"):
        spectral.dct_basis(0)
    with pytest.raises(ValueError, match=r"expected an array of shape \(\.\.\., K, d\), got shape \(16,\)"):
        spectral.dct(np.ones(16))
    c = np.ones((16, 2))
    assert spectral.split_coefficients(c, 1)[0].shape == (1, 2)  # one coarse coefficient is allowed
    assert spectral.split_coefficients(c, 15)[1].shape == (1, 2)
    with pytest.raises(ValueError, match=r"split must satisfy 0 < split < K=16, got 0"):
        spectral.split_coefficients(c, 0)
    with pytest.raises(ValueError, match=r"^k is required when high is None$"):
        spectral.merge_coefficients(c[:4], None)
    with pytest.raises(ValueError, match=r"cut must satisfy 0 <= cut < K=16, got 16"):
        spectral.truncate_high(c, 16)
    with pytest.raises(ValueError, match=r"expected coefficients of shape \(K, d\), got \(16,\)"):
        spectral.cosine_series(np.ones(16), 0.0)


def test_merge_keeps_batch_axes_dtype_and_concatenates_along_frequency():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(2, 3, 16, 5)).astype(np.float32)  # (batch, robots, K, d), d != split
    low, high = spectral.split_coefficients(c, 4)
    np.testing.assert_array_equal(spectral.merge_coefficients(low, high), c)
    coarse = spectral.merge_coefficients(low, None, k=16)
    assert coarse.shape == (2, 3, 16, 5) and coarse.dtype == np.float32
    np.testing.assert_array_equal(coarse[..., :4, :], low)
    assert not coarse[..., 4:, :].any()


def test_truncate_high_computes_in_float64_whatever_the_input():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(16, 3))
    ref = spectral.truncate_high(a, 6)
    out32 = spectral.truncate_high(a.astype(np.float32), 6)
    assert out32.dtype == np.float64
    np.testing.assert_allclose(out32, spectral.truncate_high(a.astype(np.float32).astype(np.float64), 6))
    ints = np.arange(48).reshape(16, 3) % 5  # integer actions are filtered, not rounded
    np.testing.assert_allclose(spectral.truncate_high(ints, 6), spectral.truncate_high(ints.astype(float), 6))
    assert not np.allclose(ref, a)


def test_cosine_series_scalar_tick_gives_one_action():
    c = spectral.dct(np.arange(32, dtype=float).reshape(16, 2))
    one = spectral.cosine_series(c, 2)
    assert one.shape == (2,)
    np.testing.assert_allclose(one, [4.0, 5.0], atol=1e-12)
    assert spectral.cosine_series(c, [2]).shape == (1, 2)


def test_chunk_actions_defaults_to_the_start_and_refuses_empty_or_flat_input():
    a = np.arange(10, dtype=float).reshape(5, 2)
    np.testing.assert_array_equal(spectral.chunk_actions(a, 3), a[:3])
    np.testing.assert_array_equal(spectral.chunk_actions(a[:1], 3), a[[0, 0, 0]])  # one-step episode
    for bad in (np.zeros((0, 2)), np.arange(5.0)):
        with pytest.raises(ValueError, match=r"expected a non-empty \(T, d\) action array, got shape"):
            spectral.chunk_actions(bad, 3)
