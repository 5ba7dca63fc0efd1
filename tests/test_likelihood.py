import math

import pytest
import torch

from artiseg.core.likelihood import gaussian_loglik, hull_loglik, integrate_frames, robust_loglik


def test_hull_loglik_counts_frames_outside_beyond_the_tolerance():
    sampled = torch.ones(10, 2, 3)  # (F, R, P): everything inside
    sampled[:3, 0, 1] = -1.0  # part 0 carries voxel 1 outside in 3 of 10 frames
    sampled[:1, 1, 2] = -1.0  # part 1 carries voxel 2 outside in 1 frame (within the tolerance)
    sampled[:5, 1, 0] = -0.05  # just outside, within the margin
    out = hull_loglik(sampled, margin=0.1, penalty=2.0, frames=20, tolerance=0.1)
    expected = torch.zeros(2, 3)
    expected[0, 1] = -2.0 * 20 * (0.3 - 0.1)
    torch.testing.assert_close(out, expected)


def test_hull_loglik_is_independent_of_the_frame_sampling():
    sampled = torch.ones(8, 1, 1)
    sampled[::2] = -1.0  # outside in half the frames
    every = hull_loglik(sampled, 0.0, 1.0, frames=8)
    half = hull_loglik(torch.tensor([-1.0, 1.0, -1.0, 1.0])[:, None, None], 0.0, 1.0, frames=8)  # 4 of the 8
    torch.testing.assert_close(every, half)
    assert float(every) == pytest.approx(-4.0)


def test_hull_loglik_off():
    assert bool((hull_loglik(-torch.ones(4, 2, 3), 0.0, 0.0, frames=4) == 0).all())


def test_robust_loglik_caps_a_frame_misfit_and_integrate_adds_label_zero():
    res = torch.tensor([[[0.0, 10.0]]])  # (T=1, R=1, P=2)
    sigma = torch.ones(1, 1)
    ll, inlier = robust_loglik(res, sigma, 0.2, math.log(1 / 24))
    assert float(ll[0, 0, 1]) == pytest.approx(math.log(0.2 / 24), rel=1e-4)
    assert float(inlier[0, 0, 0]) > 0.95 and float(inlier[0, 0, 1]) < 1e-6
    ev = integrate_frames(ll, math.log(1 / 24), torch.ones(1))
    assert ev.shape == (2, 2) and float(ev[0, 0]) == pytest.approx(math.log(1 / 24))


def test_gaussian_loglik_closed_form_with_sigma_not_one():
    # pins log N(r; 0, sigma^2) = -0.5 log(2 pi) - log(sigma) - r^2 / (2 sigma^2), sigma in world units (not sigma^2)
    res = torch.tensor([[[2.0, 0.0]]], dtype=torch.float64)  # (T=1, R=1, P=2)
    sigma = torch.full((1, 1), 2.0, dtype=torch.float64)
    ll = gaussian_loglik(res, sigma)
    assert float(ll[0, 0, 0]) == pytest.approx(-0.5 * math.log(2 * math.pi) - math.log(2.0) - 0.5, abs=1e-12)
    assert float(ll[0, 0, 1]) == pytest.approx(-0.5 * math.log(2 * math.pi) - math.log(2.0), abs=1e-12)


def test_robust_loglik_is_the_weighted_mixture_of_inlier_and_outlier():
    # pins the mixture (1 - eps) N(r; 0, sigma^2) + eps / w, and the inlier responsibility as its first term's share
    res = torch.zeros(1, 1, 1, dtype=torch.float64)
    sigma = torch.ones(1, 1, dtype=torch.float64)
    outlier = math.log(1 / 24)
    ll, inlier = robust_loglik(res, sigma, 0.2, outlier)
    gauss = 1 / math.sqrt(2 * math.pi)  # N(0; 0, 1)
    mix = 0.8 * gauss + 0.2 / 24
    assert float(ll) == pytest.approx(math.log(mix), abs=1e-12)
    assert float(inlier) == pytest.approx(0.8 * gauss / mix, abs=1e-12)


def test_integrate_frames_sums_label_zero_over_the_weighted_frames():
    # pins row 0 (label 0) = sum_t w_t * outlier, the same weighted sum over frames as the parts' rows
    out = math.log(1 / 24)
    ll = torch.full((3, 2, 5), -1.5, dtype=torch.float64)  # (T=3, R=2, P=5)
    ev = integrate_frames(ll, out, torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(ev[0], torch.full((5,), 3 * out, dtype=torch.float64))
    torch.testing.assert_close(ev[1:], torch.full((2, 5), -4.5, dtype=torch.float64))
    ev = integrate_frames(ll.new_full((4, 2, 5), -1.5), out, torch.full((4,), 0.5, dtype=torch.float64))
    torch.testing.assert_close(ev[0], torch.full((5,), 2 * out, dtype=torch.float64))
    torch.testing.assert_close(ev[1:], torch.full((2, 5), -3.0, dtype=torch.float64))


def test_frame_weights_rescale_to_the_evidence_frames():
    from artiseg.core.likelihood import frame_weights

    like = torch.zeros(1, dtype=torch.float64)
    assert torch.equal(frame_weights(10, 5.0, like=like), torch.full((10,), 0.5, dtype=torch.float64))
    assert torch.equal(frame_weights(4, 0.0, like=like), torch.ones(4, dtype=torch.float64))  # 0: one each


def test_evidence_summed_a_chunk_of_frames_at_a_time_is_the_evidence_of_all_frames():
    from artiseg.core.likelihood import EvidenceSum, frame_weights

    torch.manual_seed(0)
    ll, sampled = torch.randn(7, 3, 20) * 5, torch.randn(7, 3, 20)
    total = EvidenceSum(margin=0.3)
    for span in (slice(0, 2), slice(2, 3), slice(3, 7)):
        total.add(ll[span], sampled[span])
    got = total.total(-2.0, 5.0, penalty=1.5, stands_for=20, tolerance=0.1)
    want = integrate_frames(ll, -2.0, frame_weights(7, 5.0, like=ll))
    want[1:] += hull_loglik(sampled, 0.3, 1.5, 20, 0.1)
    # float32 sums of 7 terms of about 5 nats in another order
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-6)
