"""Checks of the random periodic sample generator (paper section 3, step 1)."""

import numpy as np
import pytest

from jaxdem.lab import generate_sample

PAPER_DIAMETERS = [0.4e-3, 0.5e-3, 0.6e-3]
PAPER_FRACTIONS = [0.5, 0.3, 0.2]
SOLID_FRACTION = {2: 0.4, 3: 0.3}


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def paper_sample(request):
    dim = request.param
    return dim, generate_sample(1000, PAPER_DIAMETERS, PAPER_FRACTIONS, dim, SOLID_FRACTION[dim], seed=1)


def test_counts_exact(paper_sample):
    _, (_, _, radius) = paper_sample
    for d, count in zip(PAPER_DIAMETERS, [500, 300, 200]):
        assert np.count_nonzero(np.isclose(radius, d / 2)) == count
    assert len(radius) == 1000
    # shuffled, not sorted by size
    assert not np.all(np.diff(radius) >= 0) and not np.all(np.diff(radius) <= 0)


def test_no_overlap_minimum_image(paper_sample):
    dim, (box, position, radius) = paper_sample
    side = box[0, 0]
    np.testing.assert_allclose(box, np.eye(dim) * side)
    assert position.shape == (1000, dim)
    assert np.all(position >= 0) and np.all(position < side)
    delta = position[:, None, :] - position[None, :, :]
    delta -= side * np.round(delta / side)
    dist = np.sqrt(np.sum(delta**2, axis=-1))
    reach = radius[:, None] + radius[None, :]
    np.fill_diagonal(dist, np.inf)
    assert np.all(dist >= reach * (1 - 1e-12))


def test_solid_fraction(paper_sample):
    dim, (box, _, radius) = paper_sample
    solids = np.sum(np.pi * radius**2) if dim == 2 else np.sum(4 / 3 * np.pi * radius**3)
    np.testing.assert_allclose(solids / abs(np.linalg.det(box)), SOLID_FRACTION[dim], rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_deterministic_per_seed(dim):
    args = (200, PAPER_DIAMETERS, PAPER_FRACTIONS, dim, SOLID_FRACTION[dim])
    a = generate_sample(*args, seed=7)
    b = generate_sample(*args, seed=7)
    c = generate_sample(*args, seed=8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[1], c[1])
    assert not np.array_equal(a[2], c[2])


def test_counts_rounding_sums_to_n():
    _, _, radius = generate_sample(10, [1.0, 2.0, 3.0], [1, 1, 1], 2, 0.2, seed=0)
    counts = [np.count_nonzero(radius == r) for r in (0.5, 1.0, 1.5)]
    assert sum(counts) == 10 and sorted(counts) == [3, 3, 4]


@pytest.mark.parametrize("dim", [2, 3])
def test_too_dense_raises(dim):
    with pytest.raises(ValueError, match="lower solid_fraction"):
        generate_sample(100, PAPER_DIAMETERS, PAPER_FRACTIONS, dim, 0.75, seed=0, max_tries_per_particle=2000)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        generate_sample(10, [1.0], [1.0], 4, 0.2, seed=0)
    with pytest.raises(ValueError):
        generate_sample(10, [1.0, 2.0], [1.0], 2, 0.2, seed=0)
    with pytest.raises(ValueError):
        generate_sample(10, [1.0], [1.0], 2, 1.2, seed=0)


def _near_pair_id_gaps(position, box, reach):
    """|i − j| of the pairs closer than ``reach`` (minimum image)."""
    side = box[0, 0]
    delta = position[:, None, :] - position[None, :, :]
    delta -= side * np.round(delta / side)
    i, j = np.nonzero(np.triu(np.sum(delta**2, axis=-1) < reach**2, 1))
    return np.abs(i - j)


def test_sample_numbered_along_space(paper_sample):
    """Generated ids follow space (Z-order of cells): near neighbours have nearby ids,
    far closer than in a random numbering of the same sample."""
    dim, (box, position, radius) = paper_sample
    reach = 2.2 * radius.max()
    gaps = _near_pair_id_gaps(position, box, reach)
    shuffled = np.random.default_rng(0).permutation(len(radius))
    random_gaps = _near_pair_id_gaps(position[shuffled], box, reach)
    assert len(gaps) == len(random_gaps) > 0
    assert np.median(gaps) < 0.25 * np.median(random_gaps)


@pytest.mark.parametrize("periodic", [True, False])
def test_spatial_order_depends_only_on_the_positions(periodic):
    """A permutation, the same whatever the input numbering, and monotone along the curve."""
    from jaxdem.space.order import morton_key, spatial_order
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 1.0, (500, 3)) * [2.0, 1.0, 1.5]
    box = np.diag([2.0, 1.0, 1.5]) if periodic else None
    order = spatial_order(x, 0.1, box)
    np.testing.assert_array_equal(np.sort(order), np.arange(500))
    shuffle = rng.permutation(500)
    np.testing.assert_array_equal(x[shuffle][spatial_order(x[shuffle], 0.1, box)], x[order])
    # interleaved bits: the 2 x 2 x 2 block of cells at the origin comes first
    assert morton_key(np.array([[1, 1, 1]]))[0] == 7 and morton_key(np.array([[2, 0, 0]]))[0] == 8
    with pytest.raises(ValueError, match="cell_size"):
        spatial_order(x, 0.0, box)
    with pytest.raises(ValueError, match="position"):
        spatial_order(x[:, :1], 0.1, box)
