"""Synthetic FlyingThings3D-like pairs: exact disparity (the right view warped by the ground truth is
the left view away from occlusions), determinism, the generate folder round trip, textures, CLI."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from ccnext_core.scenes import flyingthings as ss

SMALL = ss.SynthConfig(width=160, height=96, atlas_textures=32)


def warp_error(sample, offset=0.0):
    """(share of left pixels visible in the right view, mean and 99th percentile |right warped by
    the left ground truth (+ offset px) - left| in grey levels over those pixels)."""
    h, w = sample.disparity_left.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = u - sample.disparity_left - offset
    warped = cv2.remap(sample.right, x, v, cv2.INTER_LINEAR).astype(np.float32)
    # Visible in the right view: the right view's own ground truth agrees where the pixel lands.
    landed = cv2.remap(sample.disparity_right, x, v, cv2.INTER_LINEAR)
    visible = (x >= 0) & (np.abs(landed - sample.disparity_left) < 0.01 * sample.disparity_left)
    error = np.abs(warped - sample.left.astype(np.float32)).mean(-1)[visible]
    return visible.mean(), error.mean(), np.percentile(error, 99)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_right_view_warped_by_the_ground_truth_is_the_left_view(index):
    sample = ss.render_pair(SMALL, 0, index, ss.build_atlas(SMALL, 0))
    assert sample.left.shape == sample.right.shape == (96, 160, 3) and sample.left.dtype == np.uint8
    assert (sample.disparity_left > 0).all() and (sample.disparity_left <= SMALL.max_disparity * 160).all()
    visible, mean, p99 = warp_error(sample)
    assert visible > 0.6                    # occlusions and the left border are the rest
    assert mean < 0.8 and p99 < 8           # grey levels: bilinear resampling of the textures
    # One pixel off is clearly worse: the check can fail.
    assert warp_error(sample, offset=1.0)[1] > 2 * mean


def test_background_plane_alone_is_consistent_everywhere():
    config = dataclasses.replace(SMALL, objects=(0, 0))
    sample = ss.render_pair(config, 0, 4, ss.build_atlas(config, 0))
    visible, mean, _ = warp_error(sample)
    assert visible > 0.95 and mean < 0.3
    # A plane's disparity is affine in the image (the inverse depth of a plane is).
    d = sample.disparity_left.astype(np.float64)
    assert np.abs(d[:, 2:] - 2 * d[:, 1:-1] + d[:, :-2]).max() < 1e-3
    assert np.abs(d[2:] - 2 * d[1:-1] + d[:-2]).max() < 1e-3


def test_sphere_depth_is_exact():
    centre, radius = np.array([0.3, -0.2, 5.0], np.float32), 1.0
    sphere = ss._Primitive(3, centre, np.eye(3, dtype=np.float32), np.full(3, radius, np.float32), 0, 1.0,
                           np.zeros(2, np.float32))
    xn, yn = np.array([[0.3 / 5.0]], np.float32), np.array([[-0.2 / 5.0]], np.float32)
    z = ss._depth(sphere, 0.0, xn, yn)       # the ray through the centre meets the sphere at t = |c| - r
    assert z[0, 0] == pytest.approx((np.linalg.norm(centre) - radius) / np.linalg.norm([0.06, -0.04, 1]),
                                    rel=1e-5)
    assert np.isinf(ss._depth(sphere, 0.0, np.array([[1.0]], np.float32), yn))[0, 0]


def _scene_and_rays(index, camera_x=0.0):
    config = ss.SynthConfig()
    rng = np.random.default_rng([0, index, 11])
    fx, baseline = rng.uniform(*config.fx_range) * config.width, rng.uniform(*config.baseline_range)
    cx, cy = 321.7, 97.2
    primitives = ss._scene(config, rng, fx, baseline, cx, cy)
    xn = ((np.arange(config.width, dtype=np.float32) - cx) / fx)[None]
    yn = ((np.arange(config.height, dtype=np.float32) - cy) / fx)[:, None]
    return config, primitives, fx, baseline, cx, cy, xn, yn


@pytest.mark.parametrize("index", [0, 1])
def test_background_homography_matches_the_ray_cast_texels(index):
    config, primitives, fx, baseline, cx, cy, xn, yn = _scene_and_rays(index)
    background = primitives[0]
    for camera_x in (0.0, baseline):
        # The oracle: cast every pixel's ray onto the plane, texel = density * surface coordinate + offset.
        with np.errstate(divide="ignore"):
            depth = ss._depth(background, camera_x, xn, yn).astype(np.float64)
        s, r, _ = ss._surface(background, camera_x, xn, yn, depth)
        u, v = s * background.density + background.offset[0], r * background.density + background.offset[1]
        y, x = np.mgrid[0:config.height, 0:config.width]
        mapped = ss.background_homography(background, camera_x, fx, cx, cy) @ np.stack(
            [x.ravel(), y.ravel(), np.ones(x.size)])
        assert np.abs(mapped[0] / mapped[2] - u.ravel()).max() < 2e-3       # texels
        assert np.abs(mapped[1] / mapped[2] - v.ravel()).max() < 2e-3


@pytest.mark.parametrize("index", [0, 1, 2])
def test_screen_bounds_contain_every_hit_and_are_tight(index):
    config, primitives, fx, baseline, cx, cy, xn, yn = _scene_and_rays(index)
    covered = bounded = 0
    for camera_x in (0.0, baseline):
        for p in primitives[1:]:
            hits = np.isfinite(ss._depth(p, camera_x, xn, yn))
            region = ss._bounds(p, camera_x, fx, cx, cy, config.width, config.height)
            if region is None:
                assert not hits.any()
                continue
            assert hits[region].sum() == hits.sum()           # no pixel that sees p lies outside
            covered, bounded = covered + hits.sum(), bounded + hits[region].size
    assert covered > 0.4 * bounded          # far tighter than the bounding sphere's 25-55 % fill


def test_views_rendered_together_equal_views_rendered_alone():
    config, primitives, fx, baseline, cx, cy, _, _ = _scene_and_rays(3)
    atlas = ss.build_atlas(dataclasses.replace(config, atlas_textures=256), 0)
    size, w, h = config.texture_size, config.width, config.height
    images, depths = ss._render_views(primitives, atlas, size, (0.0, baseline), fx, cx, cy, w, h)
    for view, camera_x in enumerate((0.0, baseline)):
        image, depth = ss._render_views(primitives, atlas, size, (camera_x,), fx, cx, cy, w, h)
        assert np.array_equal(image[0], images[view]) and np.array_equal(depth[0], depths[view])
    assert not np.array_equal(images[0], images[1])


def test_rendering_is_deterministic_by_seed_and_index():
    atlas = ss.build_atlas(SMALL, 5)
    assert np.array_equal(atlas, ss.build_atlas(SMALL, 5))
    a, b = ss.render_pair(SMALL, 5, 3, atlas), ss.render_pair(SMALL, 5, 3, atlas)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.disparity_right, b.disparity_right)
    assert not np.array_equal(a.left, ss.render_pair(SMALL, 5, 4, atlas).left)
    assert not np.array_equal(a.left, ss.render_pair(SMALL, 6, 3, ss.build_atlas(SMALL, 6)).left)
    first, second = ss.SyntheticPairs(SMALL, 8, seed=5), ss.SyntheticPairs(SMALL, 8, seed=5)
    assert all(torch.equal(first[2][k], second[2][k]) for k in first[2])
    sample = first[2]
    assert sample["first"].shape == (3, 96, 160) and sample["gt_disparity"].shape == (1, 96, 160)
    assert bool(sample["first_is_left"]) and float(sample["baseline"]) > 0


def test_photo_textures_are_used(tmp_path):
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "photo.png"), rng.integers(0, 255, (200, 240, 3), dtype=np.uint8))
    photos = ss.TextureSource([tmp_path])
    assert len(photos.paths) == 1
    config = dataclasses.replace(SMALL, photo_fraction=1.0)
    with_photos = ss.build_atlas(config, 0, photos)
    assert np.array_equal(with_photos, ss.build_atlas(config, 0, ss.TextureSource([tmp_path])))
    assert not np.array_equal(with_photos, ss.build_atlas(config, 0))
    with pytest.raises(ss.SynthError, match="does not exist"):
        ss.TextureSource([tmp_path / "nope"])


def test_generate_folder_round_trip_and_training_dataset(tmp_path, capsys):
    out = tmp_path / "synth"
    assert ss.main(["generate", "--pairs", "2", "--size", "96x64", "--out", str(out), "--seed", "2"]) == 0
    assert "2 pairs 96x64" in capsys.readouterr().out
    meta = json.loads((out / "synth.json").read_text())
    assert meta["format"] == ss.FORMAT and meta["pairs"] == 2
    config = dataclasses.replace(ss.SynthConfig(width=96, height=64))
    rendered = ss.SyntheticPairs(config, 2, seed=2)[1]
    loaded = ss.GeneratedPairs(out, 64, 96)[1]
    assert all(torch.equal(rendered[k], loaded[k]) for k in rendered)
    half = ss.GeneratedPairs(out, 32, 48)[1]            # resized: disparity scales with the width
    assert half["first"].shape == (3, 32, 48)
    assert float(half["gt_disparity"].mean()) == pytest.approx(float(rendered["gt_disparity"].mean()) / 2,
                                                               rel=0.1)

    from ccnext_core.training.train import _parser, build_datasets

    args = _parser().parse_args(["--dataset", "synthetic", "--data", str(out), "--out", str(tmp_path / "o")])
    train_set, val_set = build_datasets(args, 96, 64)
    assert isinstance(train_set, ss.GeneratedPairs) and len(train_set) == 2 and val_set is None


def test_cli_user_mistakes(tmp_path, capsys):
    assert ss.main(["generate", "--pairs", "2", "--size", "96", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "error: --size must look like 640x192, got '96'"
    assert ss.main(["generate", "--pairs", "0", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "error: --pairs must be >= 1, got 0"
    assert ss.main(["bench", "--pairs", "1", "--size", "64x32", "--textures", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip().startswith("error: texture folder")
    with pytest.raises(ss.SynthError, match="max_disparity"):
        ss.SynthConfig(max_disparity=0.01)


def test_bench_reports_a_rate(capsys):
    assert ss.main(["bench", "--pairs", "2", "--size", "64x32"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("2 pairs 64x32:") and "pairs/s" in line and "CPU" in line
