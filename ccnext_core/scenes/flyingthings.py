"""FlyingThings3D-like synthetic stereo pairs with exact disparity, for pretraining (`ccnext-synth`).

A scene is a slanted textured background plane and a few dozen-or-fewer random primitives in front
of it: flat quads and ellipses, boxes and spheres, each with its own texture (crops of real photos
given as folders, colour jittered, or procedural noise / stripes / cells), texel scale and Lambertian
shading (view independent, so both views agree). Cameras: a rectified pair with a random focal
length ``fx = U(fx_range) * width`` and baseline ``U(baseline_range)`` m, both in the range of real
rigs (OAK-D 7.5 cm .. KITTI 54 cm; fx 0.45-1.1 x width).

Both views are ray cast analytically (vectorised numpy, one z-buffer per view, the two views
evaluated together, each primitive only over its silhouette's screen bounds): the right view is the
same scene seen from ``(baseline, 0, 0)``, so occlusions and disocclusions are exact, and every
pixel's ground truth is exact: ``disparity = fx * baseline / z`` (px, positive; a left pixel ``u``
appears at ``u - d`` in the right view). Textures are functions of the 3D surface point, sampled
bilinearly, so a surface point has the same colour in both views; the background plane's texture
coordinates are a homography of the pixel, so its colour is one exact ``cv2.warpPerspective``.

Everything is a pure function of (config, seed, pair index): :class:`SyntheticPairs` renders on the
fly (in DataLoader workers), ``ccnext-synth generate`` writes pairs to a folder that
:class:`GeneratedPairs` reads back, and ``ccnext-synth bench`` measures the rendering rate.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ccnext_core.cli import quiet_closed_pipe
from ccnext_core.errors import CCNeXtError, DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
FORMAT = "ccnext-synth-1"
_LIGHT = np.array([0.35, -0.6, -0.72]) / np.linalg.norm([0.35, -0.6, -0.72])
_KINDS = (1, 2, 3, 4)                                # quad, ellipse, sphere, box
_KIND_CDF = np.cumsum([0.25, 0.15, 0.3, 0.3]) / np.sum([0.25, 0.15, 0.3, 0.3])


class SynthError(CCNeXtError, ValueError):
    """A synthetic-data request is invalid (a user mistake)."""


@dataclass(frozen=True)
class SynthConfig:
    """Scene and camera ranges. Disparities are drawn uniformly (inverse depth) in px at ``width``:
    background ``background_disparity`` x width, objects up to ``max_disparity`` x width."""

    width: int = 640
    height: int = 192
    fx_range: tuple[float, float] = (0.45, 1.1)
    baseline_range: tuple[float, float] = (0.05, 0.6)
    background_disparity: tuple[float, float] = (0.002, 0.04)
    max_disparity: float = 0.25
    objects: tuple[int, int] = (6, 14)
    object_size: tuple[float, float] = (0.06, 0.45)      # screen radius / height
    texture_size: int = 128
    atlas_textures: int = 256
    photo_fraction: float = 0.6                           # share of photo textures when photos exist

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise SynthError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        fx, baseline = self.fx_range, self.baseline_range
        if not (0 < fx[0] <= fx[1] and 0 < baseline[0] <= baseline[1]):
            raise SynthError("fx_range and baseline_range must be positive (low, high)")
        if not 0 < self.background_disparity[0] <= self.background_disparity[1] < self.max_disparity < 1:
            raise SynthError("need 0 < background disparity <= max_disparity < 1 (fractions of the width)")
        if not 0 <= self.objects[0] <= self.objects[1]:
            raise SynthError(f"objects must be (low, high) with 0 <= low <= high, got {self.objects}")


@dataclass(frozen=True)
class StereoSample:
    """One rendered pair: ``left``/``right`` (H,W,3) uint8 RGB; ``disparity_left``/``disparity_right``
    (H,W) float32 px (> 0 everywhere); ``fx`` px, ``baseline`` m, ``cx``/``cy`` px."""

    left: np.ndarray
    right: np.ndarray
    disparity_left: np.ndarray
    disparity_right: np.ndarray
    fx: float
    baseline: float
    cx: float
    cy: float


class TextureSource:
    """Photos (png/jpg under the given folders, searched recursively) that textures are cropped from;
    with no folders (or no images in them) every texture is procedural."""

    def __init__(self, folders: Sequence[str | Path] = (), max_side: int = 512) -> None:
        self.paths: list[Path] = []
        for folder in folders:
            folder = Path(folder)
            if not folder.is_dir():
                raise SynthError(f"texture folder {folder} does not exist")
            self.paths += sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        self.max_side = max_side
        self._images: dict[Path, np.ndarray] = {}

    def image(self, index: int) -> np.ndarray:
        """(h, w, 3) uint8 RGB of photo ``index``, downscaled to at most ``max_side`` px (cached)."""
        path = self.paths[index % len(self.paths)]
        if path not in self._images:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise SynthError(f"cannot read texture image {path}")
            scale = self.max_side / max(image.shape[:2])
            if scale < 1:
                image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            self._images[path] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return self._images[path]


def _noise(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, size) float32 multi-octave value noise in [0, 1]."""
    total = np.zeros((size, size), np.float32)
    octaves = int(rng.integers(2, 5))
    for octave in range(octaves):
        cells = int(rng.integers(2, 5)) * 2 ** octave
        grid = rng.random((cells, cells), dtype=np.float32)
        total += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) * 0.6 ** octave
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


def procedural_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, size, 3) uint8: coloured value noise, stripes or blurred cells."""
    kind = rng.integers(3)
    if kind == 0:
        pattern = _noise(rng, size)
    elif kind == 1:
        angle, period = rng.uniform(0, math.pi), rng.uniform(6, 24)
        y, x = np.mgrid[0:size, 0:size].astype(np.float32)
        phase = (x * math.cos(angle) + y * math.sin(angle)) * (2 * math.pi / period)
        pattern = 0.5 + 0.35 * np.sin(phase) + 0.3 * (_noise(rng, size) - 0.5)
    else:
        cells = int(rng.integers(4, 16))
        grid = rng.random((cells, cells), dtype=np.float32)
        pattern = cv2.resize(grid, (size, size), interpolation=cv2.INTER_NEAREST)
        pattern = cv2.GaussianBlur(pattern, (0, 0), 1.2) * 0.8 + 0.2 * _noise(rng, size)
    low, high = rng.random(3), rng.random(3)
    colour = low + (high - low) * np.clip(pattern, 0, 1)[..., None]
    return (colour * 255).astype(np.uint8)


def photo_texture(rng: np.random.Generator, image: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: a random square crop (random scale) of ``image``, colour jittered."""
    h, w = image.shape[:2]
    side = int(rng.integers(min(size // 2, h, w), min(h, w) + 1))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = cv2.resize(image[y:y + side, x:x + side], (size, size),
                      interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    gain = rng.uniform(0.75, 1.25, 3) * rng.uniform(0.8, 1.2)
    return np.clip(crop.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def build_atlas(config: SynthConfig, seed: int, textures: TextureSource | None = None) -> np.ndarray:
    """The tiled texture atlas (:func:`tile_atlas`) of ``config.atlas_textures`` textures of
    ``config.texture_size`` px, a function of ``seed`` (and of the photos)."""
    rng = np.random.default_rng([seed, 7])
    photos = textures is not None and bool(textures.paths)
    atlas = np.empty((config.atlas_textures, config.texture_size, config.texture_size, 3), np.uint8)
    for k in range(config.atlas_textures):
        if photos and rng.random() < config.photo_fraction:
            atlas[k] = photo_texture(rng, textures.image(int(rng.integers(len(textures.paths)))),
                                     config.texture_size)
        else:
            atlas[k] = procedural_texture(rng, config.texture_size)
    return tile_atlas(atlas)


@dataclass(frozen=True)
class _Primitive:
    """kind 0 plane (background, unbounded), 1 quad, 2 ellipse, 3 sphere, 4 box. ``centre`` (3,) m;
    ``axes`` (3,3) orthonormal columns (planes: e1, e2, normal); ``size`` (3,) half extents / radius;
    texture id, texels per metre, texture offset (2,) texels. ``corners``: the corners (x, y, z) m of
    a quad's or box's bounding rectangle or box, as floats (derived, for the screen bounds)."""

    kind: int
    centre: np.ndarray
    axes: np.ndarray
    size: np.ndarray
    texture: int
    density: float
    offset: np.ndarray
    corners: tuple[tuple[float, float, float], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        corners = ()
        if self.kind in (1, 2, 4):
            depths = (-1, 1) if self.kind == 4 else (0,)
            signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in depths], np.float64)
            points = self.centre.astype(np.float64) + (signs * self.size) @ self.axes.astype(np.float64).T
            corners = tuple(tuple(float(c) for c in point) for point in points)
        object.__setattr__(self, "corners", corners)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    a, b, c, d = q / np.linalg.norm(q)
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def _scene(config: SynthConfig, rng: np.random.Generator, fx: float, baseline: float, cx: float,
           cy: float) -> list[_Primitive]:
    """Background plane first, then the objects; depths from disparities drawn uniformly."""
    w, h = config.width, config.height
    focal_baseline = fx * baseline
    textures = config.atlas_textures

    def surface(kind: int, centre: np.ndarray, axes: np.ndarray, size: np.ndarray,
                depth: float) -> _Primitive:
        texels_per_pixel = rng.uniform(0.3, 1.2)
        density = texels_per_pixel * fx / depth
        half = config.texture_size / 2 - 1
        if kind:       # an object's texture coordinates stay inside its tile: no wrapping needed
            extent = {1: max(size[0], size[1]), 2: max(size[0], size[1]), 3: math.pi * size[0],
                      4: float(size.max())}[kind]
            density = min(density, half / extent)
            offset = np.full(2, config.texture_size / 2)
        else:
            offset = rng.uniform(0, config.texture_size, 2)
        f32 = np.float32
        return _Primitive(kind, centre.astype(f32), axes.astype(f32), size.astype(f32),
                          int(rng.integers(textures)), density, offset.astype(f32))

    # Background: inverse depth affine in the image, 1/z = alpha + beta*x_n + gamma*y_n, i.e. the plane
    # beta X + gamma Y + alpha Z = 1; its disparity stays within +-50 % of the centre value.
    low, high = config.background_disparity
    d_centre = rng.uniform(low, high) * w
    alpha = d_centre / focal_baseline
    beta, gamma = rng.uniform(-0.5, 0.5, 2) * alpha / np.array([w / (2 * fx), h / (2 * fx)]) / 2
    normal = np.array([beta, gamma, alpha])
    primitives = [surface(0, normal, np.eye(3), np.zeros(3), 1 / alpha)]
    # An object's nearest point is at z - radius >= 0.7 z: its disparity stays below max_disparity.
    d_high = config.max_disparity * w * 0.7
    d_low = min(d_centre * 1.6, d_high)
    for _ in range(int(rng.integers(config.objects[0], config.objects[1] + 1))):
        disparity = rng.uniform(d_low, d_high)
        z = focal_baseline / disparity
        u, v = rng.uniform(-0.1 * w, 1.1 * w), rng.uniform(-0.1 * h, 1.1 * h)
        radius = min(rng.uniform(*config.object_size) * h / fx * z, 0.3 * z)
        centre = np.array([(u - cx) * z / fx, (v - cy) * z / fx, z])
        kind = _KINDS[int(np.searchsorted(_KIND_CDF, rng.random(), side="right"))]    # = rng.choice(p=...)
        axes = _rotation(rng)
        if kind in (1, 2):
            if abs(axes[2, 2]) < 0.35:       # keep flat shapes from being seen edge-on
                axes = np.eye(3) @ _rotation_about_x(rng.uniform(-1.0, 1.0))
            size = np.array([rng.uniform(0.5, 1.0), rng.uniform(0.4, 1.0), 0.0])
        elif kind == 3:
            size = np.full(3, 0.8)
        else:
            size = rng.uniform(0.35, 0.75, 3)
        size = radius * size / max(1.0, float(np.linalg.norm(size)))     # inside the bounding sphere
        primitives.append(surface(kind, centre, axes, size, z))
    return primitives


def _rotation_about_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _bounds(p: _Primitive, camera_x: float, fx: float, cx: float, cy: float, w: int, h: int
            ) -> tuple[slice, slice] | None:
    """Pixel rows/columns that can see ``p``, None when none: the bounds of its silhouette (sphere:
    the tangent planes through the camera; quads, ellipses, boxes: the projected corners of the
    shape or of its bounding rectangle), with a hundredth of a pixel to spare for rounding."""
    x_c, y_c, z = float(p.centre[0]) - camera_x, float(p.centre[1]), float(p.centre[2])
    rho = math.hypot(*(float(v) for v in p.size)) if p.kind != 3 else float(p.size[0])
    if z - rho <= 1e-3:            # the bounding sphere must lie in front of the camera
        return None
    if p.kind == 3:
        # Planes x = k z through the camera touch the sphere where (x_c - k z_c)^2 = r^2 (1 + k^2).
        squared = rho * rho
        (x_low, x_high), (y_low, y_high) = (
            ((a * z - rho * math.sqrt(a * a + z * z - squared)) / (z * z - squared),
             (a * z + rho * math.sqrt(a * a + z * z - squared)) / (z * z - squared)) for a in (x_c, y_c))
    else:
        xs = [(x - camera_x) / depth for x, _, depth in p.corners]
        ys = [y / depth for _, y, depth in p.corners]
        x_low, x_high, y_low, y_high = min(xs), max(xs), min(ys), max(ys)
    u0, u1 = max(math.floor(cx + fx * x_low - 0.01), 0), min(math.ceil(cx + fx * x_high + 0.01) + 1, w)
    v0, v1 = max(math.floor(cy + fx * y_low - 0.01), 0), min(math.ceil(cy + fx * y_high + 0.01) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return slice(v0, v1), slice(u0, u1)


def _ray_origin(p: _Primitive, ox: float | np.ndarray) -> tuple:
    """The camera centre (ox, 0, 0) relative to ``p`` as (x, y, z) (planes: the camera centre itself);
    ``ox`` may be an array of camera positions (one per view), broadcasting against the pixels."""
    if p.kind == 0:
        return ox, np.float32(0), np.float32(0)
    return ox - p.centre[0], -p.centre[1], -p.centre[2]


def _dot(o: tuple, v: np.ndarray) -> np.ndarray | float:
    return o[0] * v[0] + o[1] * v[1] + o[2] * v[2]


def _depth(p: _Primitive, ox: float | np.ndarray, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """Depth z m (= ray parameter, the rays are (xn, yn, 1)) where the rays from (ox, 0, 0) hit ``p``,
    inf where they miss; ox (camera positions), xn, yn broadcast together."""
    o = _ray_origin(p, ox)
    with np.errstate(divide="ignore", invalid="ignore"):
        if p.kind == 0:                                  # the plane n . X = 1, n stored as centre
            n = p.centre
            return (1 - n[0] * ox) / (n[0] * xn + n[1] * yn + n[2])
        if p.kind in (1, 2):
            n = p.axes[:, 2]
            t = -_dot(o, n) / (n[0] * xn + n[1] * yn + n[2])
            e1, e2 = p.axes[:, 0], p.axes[:, 1]
            local_s = _dot(o, e1) + t * (e1[0] * xn + e1[1] * yn + e1[2])
            local_r = _dot(o, e2) + t * (e2[0] * xn + e2[1] * yn + e2[2])
            if p.kind == 1:
                inside = (np.abs(local_s) < p.size[0]) & (np.abs(local_r) < p.size[1])
            else:
                inside = (local_s * (1 / p.size[0])) ** 2 + (local_r * (1 / p.size[1])) ** 2 < 1
            return np.where(inside & (t > 0), t, np.inf)
        if p.kind == 3:
            radius = p.size[0]
            b = xn * o[0] + yn * o[1] + o[2]
            a = xn * xn + yn * yn + 1
            disc = b * b - a * (_dot(o, o) - radius * radius)
            t = (-b - np.sqrt(disc)) / a
            return np.where((disc > 0) & (t > 0), t, np.inf)
        local_o = [_dot(o, p.axes[:, k]) for k in range(3)]
        near = far = None
        for k in range(3):
            inverse = 1 / (p.axes[0, k] * xn + p.axes[1, k] * yn + p.axes[2, k])
            t1, t2 = (-p.size[k] - local_o[k]) * inverse, (p.size[k] - local_o[k]) * inverse
            entry, leave = np.minimum(t1, t2), np.maximum(t1, t2)
            near = entry if near is None else np.maximum(near, entry)
            far = leave if far is None else np.minimum(far, leave)
        return np.where((near < far) & (near > 0), near, np.inf)


def _surface(p: _Primitive, ox: float | np.ndarray, xn: np.ndarray, yn: np.ndarray, t: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | float]:
    """Texture coordinates s, r (m along the surface) and Lambertian shade of ``p`` at the hit points
    ``(ox, 0, 0) + t * (xn, yn, 1)`` (arrays that broadcast together); flat shapes' shade is one
    float."""
    o = _ray_origin(p, ox)
    hx, hy, hz = o[0] + t * xn, o[1] + t * yn, o[2] + t       # hit point relative to p
    if p.kind == 0:
        n = p.centre / np.linalg.norm(p.centre)
        return hx, hy, 0.55 + 0.45 * abs(float(n @ _LIGHT))
    if p.kind in (1, 2):
        e1, e2, n = p.axes[:, 0], p.axes[:, 1], p.axes[:, 2]
        s = e1[0] * hx + e1[1] * hy + e1[2] * hz
        r = e2[0] * hx + e2[1] * hy + e2[2] * hz
        return s, r, 0.55 + 0.45 * abs(float(n @ _LIGHT))
    if p.kind == 3:
        radius = float(p.size[0])
        nx, ny, nz = hx / radius, hy / radius, hz / radius
        shade = 0.55 + 0.45 * np.abs(nx * _LIGHT[0] + ny * _LIGHT[1] + nz * _LIGHT[2]).astype(np.float32)
        lx, ly, lz = (p.axes[0, i] * nx + p.axes[1, i] * ny + p.axes[2, i] * nz for i in range(3))
        return np.arctan2(lx, lz) * radius, np.arcsin(np.clip(ly, -1, 1)) * radius, shade
    local = [p.axes[0, k] * hx + p.axes[1, k] * hy + p.axes[2, k] * hz for k in range(3)]
    reach = [np.abs(local[k]) * np.float32(1 / p.size[k]) for k in range(3)]
    on_x = (reach[0] >= reach[1]) & (reach[0] >= reach[2])       # the face that was hit: x, y or z
    on_y = ~on_x & (reach[1] >= reach[2])
    on_xy = on_x | on_y
    facing = [np.float32(0.55 + 0.45 * abs(float(p.axes[:, k] @ _LIGHT))) for k in range(3)]
    shade = np.where(on_x, facing[0], np.where(on_y, facing[1], facing[2]))
    return np.where(on_x, local[1], local[0]), np.where(on_xy, local[2], local[1]), shade


def _texels(p: _Primitive, s: np.ndarray, r: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Atlas coordinates (px) of the surface coordinates s, r (m) of object ``p`` (inside its tile)."""
    tile_x, tile_y = tile_origin(p.texture, size)
    density = np.float32(p.density)
    return (s * density + np.float32(p.offset[0] + tile_x), r * density + np.float32(p.offset[1] + tile_y))


def background_homography(p: _Primitive, camera_x: float, fx: float, cx: float, cy: float) -> np.ndarray:
    """(3,3) float64 map from pixel (x, y, 1) to the background plane's texel coordinates (u, v, 1)
    (homogeneous, before tiling), for the camera at (camera_x, 0, 0): exact, because a ray's hit point on
    a plane is a projective function of the pixel. The hit point is (ox + t xn, t yn, t) with
    t = (1 - n_x ox) / (n . (xn, yn, 1)), and u = density s + offset_u, v = density r + offset_v."""
    n = p.centre.astype(np.float64)
    k = 1 - n[0] * camera_x
    density = float(p.density)
    offset_u, offset_v = (float(o) for o in p.offset)
    texels = np.stack([density * (camera_x * n + k * np.array([1.0, 0, 0])) + offset_u * n,
                       density * k * np.array([0, 1.0, 0]) + offset_v * n,
                       n])
    to_ray = np.array([[1 / fx, 0, -cx / fx], [0, 1 / fx, -cy / fx], [0, 0, 1]])
    return texels @ to_ray


def _background_image(p: _Primitive, atlas: np.ndarray, size: int, camera_x: float, fx: float, cx: float,
                      cy: float, w: int, h: int, out: np.ndarray | None = None) -> np.ndarray:
    """(H,W,3) uint8: the background plane alone, one perspective warp of its texture repeated over
    the texel range the image sees (the same as wrapping each texel coordinate into the tile)."""
    texels = background_homography(p, camera_x, fx, cx, cy)
    # A plane seen from in front maps the image to a convex quadrilateral: its corners bound the range.
    corners = texels @ np.array([[0, w - 1, 0, w - 1], [0, 0, h - 1, h - 1], [1, 1, 1, 1]], np.float64)
    u, v = corners[:2] / corners[2]
    first = np.floor(np.array([u.min(), v.min()]) / size)
    count = (np.floor(np.array([u.max(), v.max()]) / size) - first + 2).astype(int)
    shift = np.array([[1, 0, -first[0] * size], [0, 1, -first[1] * size], [0, 0, 1]])
    tile_x, tile_y = tile_origin(p.texture, size)
    # The background's shade is constant: shading the tile once equals shading every pixel.
    shade = 0.55 + 0.45 * abs(float(p.centre @ _LIGHT) / float(np.linalg.norm(p.centre)))
    tile = cv2.convertScaleAbs(atlas[tile_y:tile_y + size, tile_x:tile_x + size], alpha=shade)
    return cv2.warpPerspective(np.tile(tile, (count[1], count[0], 1)), shift @ texels, (w, h), dst=out,
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _render_views(primitives: list[_Primitive], atlas: np.ndarray, size: int, cameras: Sequence[float],
                  fx: float, cx: float, cy: float, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(V,H,W,3) uint8 images and (V,H,W) float32 depths m of the cameras at (camera_x, 0, 0) for
    camera_x in ``cameras``, all views evaluated together (one numpy call per step for all views).

    Pass 1 z-buffers every primitive's depth over its screen bounds (the union over the views). Each
    view's background is one perspective warp of the background's (pre-shaded) texture; then each
    object's texture coordinates and shading are computed only for the pixels it owns, sampled from
    the atlas and written over the background.
    """
    ox = np.array(cameras, np.float32)[:, None, None]
    xn_row = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    yn_column = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fx)
    xn, yn = xn_row[None, None, :], yn_column[None, :, None]
    background = primitives[0]
    images = np.empty((len(cameras), h, w, 3), np.uint8)
    for view, camera_x in enumerate(cameras):
        _background_image(background, atlas, size, camera_x, fx, cx, cy, w, h, out=images[view])
    with np.errstate(divide="ignore", invalid="ignore"):       # misses give inf / nan, masked below
        depth = _depth(background, ox, xn, yn).astype(np.float32, copy=False)
        owner = np.zeros(depth.shape, np.int16)
        regions = {}
        for number, p in enumerate(primitives[1:], 1):
            bounds = [b for b in (_bounds(p, camera_x, fx, cx, cy, w, h) for camera_x in cameras) if b]
            if not bounds:
                continue
            rows = slice(min(b[0].start for b in bounds), max(b[0].stop for b in bounds))
            columns = slice(min(b[1].start for b in bounds), max(b[1].stop for b in bounds))
            z = _depth(p, ox, xn[..., columns], yn[:, rows])
            region_depth = depth[:, rows, columns]
            nearer = z < region_depth
            if not nearer.any():
                continue
            regions[number] = rows, columns
            owner[:, rows, columns][nearer] = number
            np.minimum(region_depth, z, out=region_depth)

        # Per pixel of all views: its camera, ray and flat index, gathered by one mask per object.
        shape = depth.shape
        pixel_ox, pixel_xn, pixel_yn = (np.broadcast_to(a, shape) for a in (ox, xn, yn))
        pixel_index = np.arange(depth.size).reshape(shape)
        for number, (rows, columns) in regions.items():
            # The pixels an object owns lie inside the bounds it was z-buffered over.
            owned = owner[:, rows, columns] == number
            index = pixel_index[:, rows, columns][owned]
            if not index.size:
                continue
            p = primitives[number]
            s, r, shade = _surface(p, pixel_ox[:, rows, columns][owned], pixel_xn[:, rows, columns][owned],
                                   pixel_yn[:, rows, columns][owned], depth[:, rows, columns][owned])
            map_x, map_y = _texels(p, s, r, size)
            colour = cv2.remap(atlas, map_x[None], map_y[None], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)[0]
            if isinstance(shade, float):
                colour = cv2.convertScaleAbs(colour, alpha=shade)
            else:
                shading = cv2.cvtColor(shade[None], cv2.COLOR_GRAY2RGB)[0]
                colour = cv2.multiply(colour, shading, dtype=cv2.CV_8U)
            images.reshape(-1, 3)[index] = colour
    return images, depth


ATLAS_COLUMNS = 16


def tile_atlas(atlas: np.ndarray) -> np.ndarray:
    """(K,S,S,3) textures -> one image of (S+1)x(S+1) tiles, ``ATLAS_COLUMNS`` per row, each tile's
    last row/column repeating its first so bilinear sampling wraps inside the tile."""
    count, size = atlas.shape[:2]
    rows = -(-count // ATLAS_COLUMNS)
    tiled = np.zeros((rows * (size + 1), ATLAS_COLUMNS * (size + 1), 3), np.uint8)
    wrapped = np.concatenate([atlas, atlas[:, :1]], 1)
    wrapped = np.concatenate([wrapped, wrapped[:, :, :1]], 2)
    for k in range(count):
        y, x = divmod(k, ATLAS_COLUMNS)
        tiled[y * (size + 1):(y + 1) * (size + 1), x * (size + 1):(x + 1) * (size + 1)] = wrapped[k]
    return tiled


def tile_origin(texture: int, size: int) -> tuple[int, int]:
    """(x, y) px of texture ``texture``'s tile in the tiled atlas."""
    row, column = divmod(texture, ATLAS_COLUMNS)
    return column * (size + 1), row * (size + 1)


def render_pair(config: SynthConfig, seed: int, index: int, atlas: np.ndarray) -> StereoSample:
    """Pair ``index`` of the stream ``seed``: a pure function of (config, seed, index, atlas);
    ``atlas`` from :func:`build_atlas` with the same config."""
    rng = np.random.default_rng([seed, index, 11])
    w, h = config.width, config.height
    fx = rng.uniform(*config.fx_range) * w
    baseline = rng.uniform(*config.baseline_range)
    cx, cy = (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w, (h - 1) / 2 + rng.uniform(-0.05, 0.05) * h
    primitives = _scene(config, rng, fx, baseline, cx, cy)
    size = config.texture_size
    (left, right), (depth_left, depth_right) = _render_views(primitives, atlas, size, (0.0, baseline), fx,
                                                             cx, cy, w, h)
    scale = np.float32(fx * baseline)
    return StereoSample(left, right, scale / depth_left, scale / depth_right, float(fx), float(baseline),
                        float(cx), float(cy))


def _to_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


def _sample_dict(left: np.ndarray, right: np.ndarray, disparity_left: np.ndarray,
                 disparity_right: np.ndarray, fx: float, baseline: float) -> dict[str, torch.Tensor]:
    """The training sample layout of ``datasets.StereoPairs`` plus both views' ground truth."""
    return {"first": _to_tensor(left), "second": _to_tensor(right), "first_is_left": torch.tensor(True),
            "fx": torch.tensor(fx, dtype=torch.float32),
            "baseline": torch.tensor(baseline, dtype=torch.float32),
            "gt_disparity": torch.from_numpy(np.ascontiguousarray(disparity_left, np.float32))[None],
            "gt_disparity_second": torch.from_numpy(np.ascontiguousarray(disparity_right, np.float32))[None]}


class SyntheticPairs(Dataset):
    """``pairs`` pairs rendered on the fly (``datasets.StereoPairs`` layout plus ``gt_disparity`` and
    ``gt_disparity_second`` (1,H,W) px). The atlas is built once per process on first use."""

    def __init__(self, config: SynthConfig, pairs: int, seed: int = 0,
                 textures: TextureSource | None = None) -> None:
        if pairs < 1:
            raise SynthError(f"need at least one pair, got {pairs}")
        self.config, self.pairs, self.seed, self.textures = config, pairs, seed, textures
        self._atlas: np.ndarray | None = None

    @property
    def atlas(self) -> np.ndarray:
        if self._atlas is None:
            self._atlas = build_atlas(self.config, self.seed, self.textures)
        return self._atlas

    def __len__(self) -> int:
        return self.pairs

    def render(self, index: int) -> StereoSample:
        return render_pair(self.config, self.seed, index, self.atlas)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        sample = self.render(index)
        return _sample_dict(sample.left, sample.right, sample.disparity_left, sample.disparity_right,
                            sample.fx, sample.baseline)


def is_generated_folder(path: str | Path) -> bool:
    return (Path(path) / "synth.json").is_file()


def generate(out: str | Path, pairs: int, config: SynthConfig, seed: int = 0,
             textures: TextureSource | None = None) -> Path:
    """Write ``pairs`` pairs: ``left/NNNNNN.png``, ``right/NNNNNN.png``, ``disparity_left|right/
    NNNNNN.npy`` (float32 px), ``cameras.json`` (fx px, baseline m per pair) and ``synth.json``."""
    out = Path(out)
    for folder in ("left", "right", "disparity_left", "disparity_right"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    dataset = SyntheticPairs(config, pairs, seed, textures)
    cameras = []
    for index in range(pairs):
        sample = dataset.render(index)
        name = f"{index:06d}"
        cv2.imwrite(str(out / "left" / f"{name}.png"), cv2.cvtColor(sample.left, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "right" / f"{name}.png"), cv2.cvtColor(sample.right, cv2.COLOR_RGB2BGR))
        np.save(out / "disparity_left" / f"{name}.npy", sample.disparity_left)
        np.save(out / "disparity_right" / f"{name}.npy", sample.disparity_right)
        cameras.append({"name": name, "fx": sample.fx, "baseline": sample.baseline, "cx": sample.cx,
                        "cy": sample.cy})
    (out / "cameras.json").write_text(json.dumps(cameras, indent=1) + "\n")
    meta = {"format": FORMAT, "pairs": pairs, "seed": seed, "config": asdict(config),
            "textures": [str(p) for p in (textures.paths if textures else [])]}
    (out / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


class GeneratedPairs(Dataset):
    """A ``ccnext-synth generate`` folder as a training dataset, resized to (height, width) if needed
    (images INTER_AREA / LINEAR, disparity nearest and scaled by the width ratio)."""

    def __init__(self, folder: str | Path, height: int, width: int) -> None:
        self.folder = Path(folder)
        try:
            meta = json.loads((self.folder / "synth.json").read_text())
            self.cameras = json.loads((self.folder / "cameras.json").read_text())
        except (OSError, ValueError) as err:
            raise DatasetError(f"{folder}: not a ccnext-synth folder ({err})") from err
        if meta.get("format") != FORMAT or not self.cameras:
            raise DatasetError(f"{folder}: unknown synthetic format {meta.get('format')!r} or no pairs")
        self.height, self.width = height, width

    def __len__(self) -> int:
        return len(self.cameras)

    def _image(self, side: str, name: str) -> np.ndarray:
        from ccnext_core.stereo.images import read_rgb, resize_rgb_sharp

        return resize_rgb_sharp(read_rgb(self.folder / side / f"{name}.png"), self.width, self.height)

    def _disparity(self, side: str, name: str) -> np.ndarray:
        path = self.folder / f"disparity_{side}" / f"{name}.npy"
        try:
            disparity = np.load(path)
        except (OSError, ValueError) as err:
            raise DatasetError(f"cannot read {path}: {err}") from err
        if disparity.shape != (self.height, self.width):
            scale = self.width / disparity.shape[1]
            disparity = scale * cv2.resize(disparity, (self.width, self.height),
                                           interpolation=cv2.INTER_NEAREST)
        return disparity

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        camera = self.cameras[index]
        name = camera["name"]
        left, right = self._image("left", name), self._image("right", name)
        width = np.load(self.folder / "disparity_left" / f"{name}.npy", mmap_mode="r").shape[1]
        return _sample_dict(left, right, self._disparity("left", name), self._disparity("right", name),
                            camera["fx"] * self.width / width, camera["baseline"])


def benchmark(config: SynthConfig, pairs: int, seed: int = 0, textures: TextureSource | None = None
              ) -> dict[str, float]:
    """Render ``pairs`` pairs in this process (one thread of numpy work); pairs/s excluding the atlas."""
    dataset = SyntheticPairs(config, pairs, seed, textures)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)            # one core: numpy is single-threaded here, cv2 need not be
    started = time.perf_counter()
    assert dataset.atlas is not None     # built here, outside the timed loop
    atlas_s = time.perf_counter() - started
    started, cpu = time.perf_counter(), time.process_time()
    for index in range(pairs):
        dataset.render(index)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu
    cv2.setNumThreads(threads)
    return {"pairs": pairs, "seconds": elapsed, "pairs_per_s": pairs / elapsed, "cpu_seconds": cpu,
            "pairs_per_cpu_s": pairs / cpu, "atlas_s": atlas_s}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise SynthError(f"--size must look like 640x192, got {text!r}") from err
    return width, height


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-synth", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name, text in (("generate", "render pairs into a folder"),
                       ("bench", "measure the rendering rate (pairs/s) of this process")):
        command = commands.add_parser(name, help=text)
        command.add_argument("--pairs", type=int, required=name == "generate", default=200)
        command.add_argument("--size", default="640x192", help="WxH (default 640x192)")
        command.add_argument("--seed", type=int, default=0)
        command.add_argument("--textures", nargs="*", default=[],
                             help="folders of photos to crop textures from (default: procedural only)")
        if name == "generate":
            command.add_argument("--out", required=True)
    return parser


@quiet_closed_pipe
def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        width, height = _parse_size(args.size)
        config = SynthConfig(width=width, height=height)
        if args.pairs < 1:
            raise SynthError(f"--pairs must be >= 1, got {args.pairs}")
        textures = TextureSource(args.textures)
        if args.command == "generate":
            out = generate(args.out, args.pairs, config, args.seed, textures)
            print(f"{args.pairs} pairs {width}x{height} in {out}")
        else:
            result = benchmark(config, args.pairs, args.seed, textures)
            print(f"{result['pairs']} pairs {width}x{height}: {result['pairs_per_s']:.1f} pairs/s wall, "
                  f"{result['pairs_per_cpu_s']:.1f} pairs per CPU second (one thread; atlas "
                  f"{result['atlas_s']:.2f} s, {len(textures.paths)} photos); CPU {_cpu_name()}, "
                  f"load average {os.getloadavg()[0]:.1f}")
    except (CCNeXtError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
