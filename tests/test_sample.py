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
