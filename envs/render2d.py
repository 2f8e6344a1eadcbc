"""Tiny jnp renderer for the 2-D environments: 64x64x3 frames in [0, 1].

A frame is a static background (walls, reward areas), computed once in numpy, with the moving
parts painted on in jnp from a render state. Shapes are anti-aliased by their signed distance
(one pixel of blur), which keeps small objects such as the maze robot visible to an autoencoder.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.base import RENDER_SIZE
from envs.geometry import Walls, rasterize

WHITE = (1.0, 1.0, 1.0)
BLACK = (0.0, 0.0, 0.0)
RED = (1.0, 0.0, 0.0)
BLUE = (0.0, 0.0, 1.0)


def pixel_centers(low, high, size: int = RENDER_SIZE, y_down: bool = True) -> np.ndarray:
    """World coordinates (size, size, 2) of pixel centres; row 0 is y = low when y points down,
    y = high otherwise."""
    xs = low[0] + (np.arange(size) + 0.5) * (high[0] - low[0]) / size
    ys = low[1] + (np.arange(size) + 0.5) * (high[1] - low[1]) / size
    if not y_down:
        ys = ys[::-1]
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], -1).astype(np.float32)


def coverage_from_distance(signed_distance, pixel: float):
    """Fraction of a pixel inside a shape, from the signed distance of its centre (<0 inside)."""
    return jnp.clip(0.5 - signed_distance / pixel, 0.0, 1.0)


def disk(grid, center, radius, pixel: float):
    d = jnp.linalg.norm(grid - center, axis=-1) - radius
    return coverage_from_distance(d, pixel)


def capsule(grid, a, b, half_width, pixel: float):
    """Coverage of the segment a-b thickened by half_width (rounded ends)."""
    ab = b - a
    t = jnp.clip(((grid - a) * ab).sum(-1) / jnp.maximum((ab * ab).sum(), 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(grid - (a + t[..., None] * ab), axis=-1) - half_width
    return coverage_from_distance(d, pixel)


def paint(image, coverage, color):
    c = jnp.asarray(color, jnp.float32)
    return image * (1.0 - coverage[..., None]) + c * coverage[..., None]


def static_background(
    walls: Walls,
    world_size: float,
    disks: list[tuple[tuple[float, float], float, tuple[float, float, float]]] = (),
    wall_color=BLACK,
    size: int = RENDER_SIZE,
    supersample: int = 4,
) -> np.ndarray:
    """White image with coloured disks ((centre, radius, colour), y down) under the walls."""
    grid = pixel_centers((0.0, 0.0), (world_size, world_size), size)
    pixel = world_size / size
    img = np.ones((size, size, 3), np.float32)
    for centre, radius, color in disks:
        cov = np.clip(0.5 - (np.linalg.norm(grid - np.asarray(centre), axis=-1) - radius) / pixel, 0, 1)
        img = img * (1 - cov[..., None]) + np.asarray(color) * cov[..., None]
    wall = rasterize(walls, size, world_size, supersample)
    img = img * (1 - wall[..., None]) + np.asarray(wall_color) * wall[..., None]
    return img.astype(np.float32)
