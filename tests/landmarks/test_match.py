"""Matcher tests in the style of kornia's test_matching: hand-made inputs with known answers."""
import math

import numpy as np
import pytest

from landmarks.match import cosine_similarity, mutual_nearest_neighbours, nearest_neighbours, shape_penalty


def test_mutual_pairs_on_a_hand_made_similarity_matrix():
    sim = np.array([[0.9, 0.1, 0.3],    # 0 -> 0, and 0 is 0's best: mutual
                    [0.8, 0.2, 0.1],    # 1 -> 0, but 0 prefers 0: not mutual
                    [0.1, 0.3, 0.7]])   # 2 -> 2, 2's best is 2: mutual; column 1's best is 2 (0.3) but 2 -> 2
    i, j = mutual_nearest_neighbours(sim)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 2]
    ab, ba = nearest_neighbours(sim)
    assert ab.tolist() == [0, 0, 2] and ba.tolist() == [0, 2, 2]


def test_rectangular_and_transposed():
    sim = np.array([[0.2, 0.9], [0.95, 0.1], [0.5, 0.4]])
    i, j = mutual_nearest_neighbours(sim)
    assert list(zip(i, j)) == [(0, 1), (1, 0)]
    jt, it = mutual_nearest_neighbours(sim.T)
    assert sorted(zip(it, jt)) == [(0, 1), (1, 0)]


@pytest.mark.parametrize("shape", [(0, 0), (0, 3), (3, 0)])
def test_empty_inputs_give_no_pairs(shape):
    i, j = mutual_nearest_neighbours(np.zeros(shape))
    assert i.shape == (0,) and j.shape == (0,) and i.dtype == np.int64


def test_one_landmark_each_is_always_mutual():
    i, j = mutual_nearest_neighbours(np.array([[0.01]]))
    assert (i.tolist(), j.tolist()) == ([0], [0])


def test_cosine_similarity_shapes_and_values():
    a = np.array([[1.0, 0.0], [0.6, 0.8]], np.float32)
    b = np.array([[0.0, 1.0]], np.float32)
    s = cosine_similarity(a, b)
    assert s.shape == (2, 1) and s.dtype == np.float32
    np.testing.assert_allclose(s[:, 0], [0.0, 0.8], atol=1e-6)
    assert cosine_similarity(np.zeros((0, 2)), b).shape == (0, 1)
    with pytest.raises(ValueError, match="equal D"):
        cosine_similarity(a, np.zeros((1, 3)))


def test_shape_penalty_values_by_hand():
    assert shape_penalty([10, 20], [10, 20]) == pytest.approx(1.0)
    # widths 10 vs 20: 10/20; heights 20 vs 20: 0 -> exp(0.25)
    assert shape_penalty([10, 20], [20, 20]) == pytest.approx(math.exp(0.25))
    # both sides differ by half: exp(0.5 * (0.5 + 0.5))
    assert shape_penalty([10, 10], [20, 20]) == pytest.approx(math.exp(0.5))
    # a degenerate box against a real one: the maximum, e
    assert shape_penalty([0, 0], [5, 5]) == pytest.approx(math.e)
    p = shape_penalty(np.ones((4, 1, 2)), np.ones((1, 3, 2)) * 2)
    assert p.shape == (4, 3) and np.allclose(p, math.exp(0.5))


def test_shape_penalty_is_symmetric():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(1, 100, (20, 2)), rng.uniform(1, 100, (20, 2))
    np.testing.assert_allclose(shape_penalty(a, b), shape_penalty(b, a))
    assert (shape_penalty(a, b) >= 1).all() and (shape_penalty(a, b) <= math.e).all()
