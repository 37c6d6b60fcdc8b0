"""Least-squares scale/shift, Umeyama, depth <-> disparity."""
import cv2
import numpy as np
import pytest
import torch

from depthsync_tasks.geometry.alignment import (
    depth_from_disparity,
    disparity_from_depth,
    lstsq_scale,
    lstsq_scale_shift,
    umeyama,
)

torch.set_num_threads(1)


# ---------------------------------------------------------------------- least squares
def test_lstsq_scale_shift_recovers_known_values_numpy():
    rng = np.random.default_rng(0)
    pred = rng.uniform(0.1, 1.0, (3, 8, 9)).astype(np.float32)
    s, b = lstsq_scale_shift(pred, 2.5 * pred.astype(np.float64) - 0.7)
    assert isinstance(s, float) and isinstance(b, float)
    assert s == pytest.approx(2.5, rel=1e-9) and b == pytest.approx(-0.7, abs=1e-9)


def test_lstsq_scale_shift_uses_only_masked_pixels():
    rng = np.random.default_rng(1)
    pred = rng.uniform(0, 1, (2, 6, 7))
    target = 3.0 * pred + 1.0
    mask = rng.random(pred.shape) < 0.5
    target[~mask] = 1e6  # garbage outside the mask
    target[0, 0, 0] = np.nan  # non-finite is always left out
    s, b = lstsq_scale_shift(pred, target, mask)
    assert s == pytest.approx(3.0) and b == pytest.approx(1.0)


def test_lstsq_scale_shift_matches_numpy_lstsq_on_noisy_data():
    rng = np.random.default_rng(2)
    pred = rng.normal(size=500)
    target = 0.3 * pred + 2.0 + rng.normal(scale=0.1, size=500)
    A = np.c_[pred, np.ones_like(pred)]
    ref = np.linalg.lstsq(A, target, rcond=None)[0]
    np.testing.assert_allclose(lstsq_scale_shift(pred, target), ref, rtol=1e-10)


def test_lstsq_scale_shift_torch_is_differentiable():
    pred = torch.rand(2, 5, 6, dtype=torch.float64, requires_grad=True)
    target = torch.rand(2, 5, 6, dtype=torch.float64)
    s, b = lstsq_scale_shift(pred, target)
    assert s.ndim == 0 and s.requires_grad
    ref = np.linalg.lstsq(np.c_[pred.detach().reshape(-1), np.ones(60)], target.reshape(-1).numpy(), rcond=None)[0]
    np.testing.assert_allclose([s.item(), b.item()], ref, rtol=1e-10)
    assert torch.autograd.gradcheck(lambda p: torch.stack(lstsq_scale_shift(p, target)), (pred,))


def test_lstsq_scale_shift_degenerate_inputs_raise():
    with pytest.raises(ValueError, match="needs at least 2 valid pixels, got 1"):
        lstsq_scale_shift(np.array([1.0, 2.0]), np.array([1.0, 2.0]), np.array([True, False]))
    with pytest.raises(ValueError, match="pred is constant over the 12 valid pixels"):
        lstsq_scale_shift(np.full((3, 4), 0.5), np.random.rand(3, 4))
    with pytest.raises(ValueError, match=r"pred \(3, 4\) and target \(4, 3\) must have the same shape"):
        lstsq_scale_shift(np.ones((3, 4)), np.ones((4, 3)))


def test_lstsq_scale():
    rng = np.random.default_rng(3)
    pred = rng.uniform(0.5, 2, 100)
    assert lstsq_scale(pred, 1.7 * pred) == pytest.approx(1.7)
    t = lstsq_scale(torch.tensor(pred), torch.tensor(1.7 * pred), torch.ones(100, dtype=torch.bool))
    assert float(t) == pytest.approx(1.7)
    with pytest.raises(ValueError, match="pred is zero on all 100 valid pixels"):
        lstsq_scale(np.zeros(100), pred)


# ---------------------------------------------------------------------- Umeyama
def _random_similarity(seed):
    rng = np.random.default_rng(seed)
    R, _ = cv2.Rodrigues(rng.normal(size=(3, 1)))
    return float(rng.uniform(0.2, 5.0)), R, rng.normal(size=3) * 3


def test_umeyama_recovers_known_similarity():
    for seed in range(5):
        s, R, t = _random_similarity(seed)
        src = np.random.default_rng(10 + seed).normal(size=(20, 3))
        dst = s * src @ R.T + t
        s2, R2, t2 = umeyama(src, dst)
        assert s2 == pytest.approx(s, rel=1e-10)
        np.testing.assert_allclose(R2, R, atol=1e-10)
        np.testing.assert_allclose(t2, t, atol=1e-9)
        assert np.linalg.det(R2) == pytest.approx(1.0)


def test_umeyama_without_scale_and_reflection_guard():
    _, R, t = _random_similarity(7)
    src = np.random.default_rng(0).normal(size=(10, 3))
    s2, R2, t2 = umeyama(src, src @ R.T + t, with_scale=False)
    assert s2 == 1.0
    np.testing.assert_allclose(R2, R, atol=1e-10)
    # a mirrored point set must still give a proper rotation (eq. 39), not a reflection
    mirrored = src * np.array([1.0, 1.0, -1.0])
    _, R3, _ = umeyama(src, mirrored)
    assert np.linalg.det(R3) == pytest.approx(1.0)


def test_umeyama_degenerate_inputs_raise():
    with pytest.raises(ValueError, match="needs at least 3 point pairs, got 2"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="all src points coincide"):
        umeyama(np.ones((5, 3)), np.random.rand(5, 3))
    with pytest.raises(ValueError, match=r"src and dst must both be \[N,3\]"):
        umeyama(np.zeros((5, 2)), np.zeros((5, 2)))


# ---------------------------------------------------------------------- depth <-> disparity
def test_depth_from_disparity_hand_computed():
    disp = np.array([[[1.0, 0.5, 0.25, 0.0]]])
    np.testing.assert_allclose(depth_from_disparity(disp), [[[1.0, 2.0, 4.0, 100.0]]])
    # shift added before inversion; floor = min_disparity * max(disparity) = 0.1
    np.testing.assert_allclose(depth_from_disparity(disp, shift=0.5, min_disparity=0.1),
                               [[[1 / 1.5, 1.0, 1 / 0.75, 2.0]]])
    np.testing.assert_allclose(depth_from_disparity(disp, shift=-0.2, min_disparity=0.1),
                               [[[1.25, 1 / 0.3, 10.0, 10.0]]])


def test_depth_disparity_round_trip_torch_and_numpy():
    disp = torch.rand(3, 4, 5, dtype=torch.float64) * 0.9 + 0.1
    depth = depth_from_disparity(disp, shift=0.05)
    assert isinstance(depth, torch.Tensor)
    torch.testing.assert_close(disparity_from_depth(depth, shift=0.05), disp)
    np.testing.assert_allclose(disparity_from_depth(depth_from_disparity(disp.numpy())), disp.numpy())


def test_depth_from_disparity_is_differentiable():
    disp = (torch.rand(2, 3, 4, dtype=torch.float64) + 0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: depth_from_disparity(d, shift=0.1), (disp,))


def test_conversion_errors():
    with pytest.raises(ValueError, match="disparity must have a positive maximum"):
        depth_from_disparity(np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match=r"min_disparity must be in \(0, 1\]"):
        depth_from_disparity(np.ones((1, 2, 2)), min_disparity=0.0)
    with pytest.raises(ValueError, match="depth must be positive everywhere"):
        disparity_from_depth(torch.tensor([1.0, 0.0]))


# ---------------------------------------------------------------------- symmetric fit
def test_symmetric_fit_recovers_known_scale_and_shift():
    from depthsync_tasks.geometry.alignment import fit_scale_shift, symmetric_scale_shift

    rng = np.random.default_rng(0)
    x = rng.uniform(0.2, 1.0, 5000)
    s, b = symmetric_scale_shift(x, 1.7 * x - 0.3)
    assert s == pytest.approx(1.7, rel=1e-9) and b == pytest.approx(-0.3, abs=1e-9)
    st, bt = symmetric_scale_shift(torch.from_numpy(x), torch.from_numpy(-2.0 * x + 1.0))
    assert float(st) == pytest.approx(-2.0, rel=1e-9) and float(bt) == pytest.approx(1.0, rel=1e-9)
    assert fit_scale_shift(x, 2 * x, method="symmetric")[0] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="scale fit 'median' is unknown"):
        fit_scale_shift(x, x, method="median")
    with pytest.raises(ValueError, match="symmetric_scale_shift: pred is constant"):
        symmetric_scale_shift(np.ones(10), x[:10])


def test_symmetric_fit_has_no_regression_dilution():
    """Two noisy views of one signal: least squares shrinks the scale (cov / var(pred) < 1) and is
    not inverse-consistent; the symmetric fit is, so chaining it over windows does not drift."""
    from depthsync_tasks.geometry.alignment import lstsq_scale_shift, symmetric_scale_shift

    rng = np.random.default_rng(1)
    signal = rng.uniform(0, 1, 20000)
    a = signal + rng.normal(0, 0.1, signal.size)
    b = signal + rng.normal(0, 0.1, signal.size)
    s_ls, _ = lstsq_scale_shift(a, b)
    s_sym, _ = symmetric_scale_shift(a, b)
    assert s_ls < 0.92  # var(signal) / (var(signal) + 0.01) = 0.89
    assert s_sym == pytest.approx(1.0, abs=0.02)
    s_back, _ = symmetric_scale_shift(b, a)
    assert s_sym * s_back == pytest.approx(1.0, rel=1e-9)
    assert s_ls * lstsq_scale_shift(b, a)[0] < 0.85


def test_the_configuration_offers_every_fit_and_only_those():
    """``scale.fit``'s declared choices (which the configuration, and so the command line, checks) are the
    fits alignment has: a fit added to one must be added to the other."""
    from depthsync_tasks.geometry.alignment import FITS
    from depthsync_tasks.method.config import CHOICES

    assert set(CHOICES["scale.fit"]) == set(FITS)
