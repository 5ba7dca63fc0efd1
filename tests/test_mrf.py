import itertools

import torch

from artiseg.core.estep import e_step, posterior
from artiseg.core.mrf import NeighbourCounts, mrf_log_prior, neighbour_counts, neighbour_kernel


def brute_force_counts(prob_grid, mask):
    c, d, h, w = prob_grid.shape
    out = torch.zeros_like(prob_grid)
    for i, j, k in itertools.product(range(d), range(h), range(w)):
        if not mask[i, j, k]:
            continue
        for di, dj, dk in itertools.product((-1, 0, 1), repeat=3):
            if (di, dj, dk) == (0, 0, 0):
                continue
            a, b, e = i + di, j + dj, k + dk
            if 0 <= a < d and 0 <= b < h and 0 <= e < w and mask[a, b, e]:
                out[:, i, j, k] += prob_grid[:, a, b, e]
    return out


def test_neighbour_counts_match_brute_force():
    torch.manual_seed(0)
    shape = (5, 6, 4)
    mask = torch.rand(shape) > 0.4
    flat = torch.nonzero(mask.flatten()).squeeze(1)
    prob = torch.softmax(torch.randn(3, len(flat), dtype=torch.float64), 0)
    grid = torch.zeros(3, *shape, dtype=torch.float64)
    grid.reshape(3, -1)[:, flat] = prob
    expected = brute_force_counts(grid, mask).reshape(3, -1)[:, flat]
    got = neighbour_counts(prob, flat, shape, neighbour_kernel(dtype=torch.float64))  # the 3x3x3 convolution
    assert torch.allclose(got, expected)
    assert torch.allclose(neighbour_counts(prob, flat, shape), expected)  # the box sums
    module = NeighbourCounts(flat, shape)
    assert "flat" in dict(module.named_buffers())
    assert torch.allclose(module(prob.float()), expected.float(), atol=1e-5)


def test_neighbour_counts_on_the_objects_box_match_the_whole_grid():
    # the module works on the object's bounding box: an object off in a corner of a larger grid, touching its faces
    torch.manual_seed(1)
    shape = (9, 7, 8)
    mask = torch.zeros(shape, dtype=torch.bool)
    mask[5:9, 0:4, 3:7] = torch.rand(4, 4, 4) > 0.3
    flat = torch.nonzero(mask.flatten()).squeeze(1)
    prob = torch.softmax(torch.randn(4, len(flat), dtype=torch.float64), 0)
    assert torch.allclose(NeighbourCounts(flat, shape)(prob), neighbour_counts(prob, flat, shape))


def test_prior_and_posterior_normalise():
    torch.manual_seed(0)
    counts = torch.rand(4, 50) * 26
    lp = mrf_log_prior(torch.randn(4), torch.tensor(0.7), counts)
    assert torch.allclose(lp.exp().sum(0), torch.ones(50))
    evidence = torch.randn(4, 50) * 300  # huge evidence: still exact, no NaN
    lam = posterior(evidence, lp)
    assert torch.isfinite(lam).all() and torch.allclose(lam.sum(0), torch.ones(50))


def test_beta_zero_gives_softmax_of_evidence_plus_alpha():
    evidence = torch.randn(3, 20)
    alpha = torch.tensor([0.0, 1.0, -1.0])
    lam, _ = e_step(evidence, alpha, torch.tensor(0.0), lambda p: torch.rand_like(p), torch.full((3, 20), 1 / 3))
    assert torch.allclose(lam, torch.softmax(evidence + alpha[:, None], 0), atol=1e-6)


def test_mrf_smooths_an_isolated_voxel():
    shape = (3, 3, 3)
    flat = torch.arange(27)
    counts = NeighbourCounts(flat, shape)
    evidence = torch.zeros(2, 27)
    evidence[0] = 1.0  # everything weakly prefers label 0 ...
    evidence[:, 13] = torch.tensor([0.0, 1.0])  # ... but the centre weakly prefers label 1
    lam, _ = e_step(evidence, torch.zeros(2), torch.tensor(1.0), counts, torch.softmax(evidence, 0), sweeps=3)
    assert lam[0, 13] > 0.5


def test_each_sweep_counts_the_newest_posterior():
    # two sweeps are the first sweep's posterior swept again; the counts returned are those the last sweep used
    torch.manual_seed(1)
    shape = (4, 4, 4)
    flat = torch.arange(64)
    counts = NeighbourCounts(flat, shape)
    evidence = 2.0 * torch.randn(3, 64)
    alpha, beta = torch.tensor([0.0, 0.3, -0.2]), torch.tensor(0.7)
    start = torch.softmax(torch.randn(3, 64), 0)
    first = posterior(evidence, mrf_log_prior(alpha, beta, counts(start)))
    second = posterior(evidence, mrf_log_prior(alpha, beta, counts(first)))
    lam, kappa = e_step(evidence, alpha, beta, counts, start, sweeps=2)
    assert torch.allclose(lam, second, atol=1e-6) and torch.allclose(kappa, counts(first), atol=1e-6)
    assert not torch.allclose(second, first, atol=1e-3)  # the second sweep does change the posterior
    one, kappa1 = e_step(evidence, alpha, beta, counts, start, sweeps=1)
    assert torch.allclose(one, first, atol=1e-6) and torch.allclose(kappa1, counts(start), atol=1e-6)


def test_touching_labels_are_those_the_neighbour_counts_see():

    g = torch.Generator().manual_seed(3)
    occupied = torch.rand(9, 11, 7, generator=g) < 0.4
    flat = torch.nonzero(occupied.flatten())[:, 0]
    counts = NeighbourCounts(flat, (9, 11, 7))
    labels = torch.randint(0, 12, (len(flat),), generator=g)
    onehot = torch.nn.functional.one_hot(labels, 12).T.float()
    expected = (onehot @ (counts(onehot) > 0).float().T) > 0  # the 26-neighbour counts of every label
    off = ~torch.eye(12, dtype=torch.bool)
    touch = counts.touching(labels, 12)
    assert torch.equal(touch & off, expected & off) and torch.equal(touch, touch.T)
    assert bool((touch & off).any()) and not bool((touch & off).all())


def test_neighbour_counts_a_few_labels_at_a_time_are_the_counts_of_all(monkeypatch):
    import artiseg.core.mrf as mrf

    g = torch.Generator().manual_seed(4)
    flat = torch.nonzero((torch.rand(6, 7, 8, generator=g) < 0.5).flatten())[:, 0]
    prob = torch.rand(5, len(flat), generator=g)
    whole = neighbour_counts(prob, flat, (6, 7, 8))
    monkeypatch.setattr(mrf, "_GRID_VOXELS", 1)  # one label a batch
    assert torch.equal(neighbour_counts(prob, flat, (6, 7, 8)), whole)


def test_sparse_counts_are_the_box_sums_to_the_bit():
    # the module's gathered passes add what the box sums add, in their order: equal, not merely close, on objects
    # that touch their box's faces, thin ones, a single voxel, float32 and float64
    from artiseg.core.grid import unravel
    from artiseg.core.mrf import neighbour_tables, sparse_box_counts

    g = torch.Generator().manual_seed(7)
    shapes = [((9, 7, 8), 0.5), ((12, 5, 16), 0.15), ((4, 4, 4), 1.0), ((6, 1, 9), 0.6)]
    for (shape, density), dtype in itertools.product(shapes, (torch.float32, torch.float64)):
        mask = torch.rand(shape, generator=g) < density
        flat = torch.nonzero(mask.flatten()).squeeze(1)
        prob = torch.softmax(torch.randn(6, len(flat), generator=g, dtype=dtype), 0)
        expected = neighbour_counts(prob, flat, shape)
        assert torch.equal(NeighbourCounts(flat, shape)(prob), expected)
        assert torch.equal(sparse_box_counts(prob, neighbour_tables(unravel(flat, shape), shape)), expected)
    one = torch.tensor([40])
    assert torch.equal(NeighbourCounts(one, (4, 4, 4))(torch.ones(2, 1)), torch.zeros(2, 1))  # no neighbours
    counts = NeighbourCounts(flat, shapes[-1][0])
    assert {"flat", "first", "second", "third"} <= set(dict(counts.named_buffers()))  # they move with .to()
