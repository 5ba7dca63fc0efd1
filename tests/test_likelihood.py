import math

import pytest
import torch

from artiseg.likelihood import hull_loglik, integrate_frames, robust_loglik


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
