"""Voxel-grid cloud (ccnext_core.stereo.voxel): centroids and mean colours against a brute-force loop."""

import math

import numpy as np
import pytest

from ccnext_core.stereo.voxel import voxel_grid


def _brute_force(points, colours, size):
    """{voxel index: (centroid, mean colour)} with a plain Python loop over the points."""
    groups = {}
    for p, c in zip(points.reshape(-1, 3), colours.reshape(-1, 3), strict=True):
        if not all(math.isfinite(v) for v in p):
            continue
        key = tuple(math.floor(float(v) / size) for v in p)
        groups.setdefault(key, []).append((p.astype(np.float64), c.astype(np.float64)))
    return {key: (np.mean([p for p, _ in members], axis=0), np.rint(np.mean([c for _, c in members], axis=0)))
            for key, members in groups.items()}


@pytest.mark.parametrize("size", [0.05, 0.2, 1.0])
def test_centroids_and_colours_match_a_brute_force_loop(size):
    rng = np.random.default_rng(3)
    points = rng.uniform(-2.0, 3.0, size=(40, 30, 3)).astype(np.float32)
    points[rng.random((40, 30)) < 0.2] = np.nan            # invalid pixels of an organised cloud
    points[0, 0] = (-0.0, size, 2 * size)                  # on voxel boundaries: floor decides
    colours = rng.integers(0, 256, size=(40, 30, 3), dtype=np.uint8)
    centroids, mean_rgb = voxel_grid(points, colours, size)
    expected = _brute_force(points, colours, size)
    assert centroids.dtype == np.float32 and mean_rgb.dtype == np.uint8
    assert len(centroids) == len(expected)
    matched = []   # the brute-force voxel of each output row (its centroid is nearest)
    for c in centroids:
        matched.append(min(expected, key=lambda k, c=c: np.abs(expected[k][0] - c).max()))
    assert sorted(set(matched)) == sorted(expected) and matched == sorted(matched)   # each once, in order
    got = {key: (c, rgb) for key, c, rgb in zip(matched, centroids, mean_rgb, strict=True)}
    for key, (centroid, rgb) in got.items():
        np.testing.assert_allclose(centroid, expected[key][0], atol=1e-6)
        np.testing.assert_array_equal(rgb, expected[key][1])


def test_points_of_one_voxel_become_their_mean_and_voxels_stay_apart():
    points = np.array([[0.01, 0.01, 1.01], [0.03, 0.02, 1.04], [0.11, 0.0, 1.0], [np.nan, 0, 1]], np.float32)
    colours = np.array([[10, 20, 30], [20, 40, 61], [255, 0, 0], [1, 2, 3]], np.uint8)
    centroids, mean_rgb = voxel_grid(points, colours, 0.1)
    np.testing.assert_allclose(centroids, [[0.02, 0.015, 1.025], [0.11, 0.0, 1.0]], atol=1e-6)
    np.testing.assert_array_equal(mean_rgb, [[15, 30, 46], [255, 0, 0]])   # 45.5 rounds to even 46


def test_without_colours_and_without_valid_points():
    centroids, mean_rgb = voxel_grid(np.full((4, 4, 3), np.nan, np.float32), None, 0.1)
    assert centroids.shape == (0, 3) and mean_rgb is None
    centroids, mean_rgb = voxel_grid(np.zeros((2, 3), np.float32), None, 0.5)
    assert centroids.tolist() == [[0.0, 0.0, 0.0]] and mean_rgb is None
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_grid(np.zeros((1, 3)), None, 0.0)


@pytest.mark.parametrize("spread, size", [
    (5.0, 0.05),          # keys and point numbers share one int64: the packed sort
    (170.0, 1e-4),        # 2^59.7 voxels: too many to pack with the point numbers, np.unique on keys
    (2e6, 1e-4),          # more voxels than an int64 numbers: unique index rows
])
def test_every_grouping_path_matches_the_brute_force_loop(spread, size):
    rng = np.random.default_rng(5)
    points = rng.uniform(0.0, spread, size=(3, 3))
    points = np.concatenate([points, points + size / 10, points[:1] + 3 * size])   # shared voxels
    colours = rng.integers(0, 256, size=(len(points), 3), dtype=np.uint8)
    centroids, mean_rgb = voxel_grid(points, colours, size)
    expected = _brute_force(points, colours, size)
    assert len(centroids) == len(expected)
    for row, key in enumerate(sorted(expected)):          # rows come in voxel-index order
        np.testing.assert_allclose(centroids[row], expected[key][0], rtol=1e-6)
        np.testing.assert_array_equal(mean_rgb[row], expected[key][1])
