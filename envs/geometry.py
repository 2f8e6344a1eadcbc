"""Planar wall geometry shared by the fastsim-style environments.

Walls are oriented rectangles ("thick segments") held as one struct of arrays with a leading wall
axis, so each query is a few vectorised jnp operations over all walls at once: the distance from
a point to each wall (collisions) and the first hit of a ray (lasers). (Unrolling the wall loop
at trace time fuses better on CPU but made XLA:GPU compile the rollout for minutes.) A numpy
rasteriser serves the renderers, the plots, the tests that compare a map with its bitmap, and the
fastsim environments, whose default world model is libfastsim's pixel map of these walls
(envs/fastsim.py, `PixelWorld`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Walls:
    """N oriented rectangles: centre (N, 2), unit long axis (N, 2), half length and half width (N,)."""

    center: np.ndarray
    axis: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        return np.stack([-self.axis[:, 1], self.axis[:, 0]], axis=-1)

    def __len__(self) -> int:
        return int(self.center.shape[0])

    def __add__(self, other: Walls) -> Walls:
        return Walls(*(np.concatenate([a, b]) for a, b in zip(self.fields(), other.fields())))

    def fields(self) -> tuple[np.ndarray, ...]:
        return (self.center, self.axis, self.half_length, self.half_width)

    def rows(self) -> list[tuple[float, ...]]:
        """(cx, cy, ax, ay, half_length, half_width) per wall, as Python floats (trace constants)."""
        return [(float(c[0]), float(c[1]), float(a[0]), float(a[1]), float(hl), float(hw))
                for c, a, hl, hw in zip(*self.fields())]


def walls_from_segments(segments, half_widths) -> Walls:
    """Thick segments (x1, y1, x2, y2) with a half width each: the rectangle spans the segment."""
    seg = np.asarray(segments, dtype=np.float32).reshape(-1, 4)
    hw = np.broadcast_to(np.asarray(half_widths, dtype=np.float32), (seg.shape[0],))
    a, b = seg[:, :2], seg[:, 2:]
    length = np.linalg.norm(b - a, axis=-1)
    if np.any(length <= 0):
        raise ValueError("every wall segment needs two distinct end points")
    return Walls(
        center=((a + b) / 2).astype(np.float32),
        axis=((b - a) / length[:, None]).astype(np.float32),
        half_length=(length / 2).astype(np.float32),
        half_width=hw.astype(np.float32).copy(),
    )


def border_walls(size: float, thickness: float) -> Walls:
    """Four walls whose inner faces lie at `thickness` and `size - thickness` on both axes."""
    t, s = thickness, size
    h = t / 2
    return walls_from_segments(
        [(0, h, s, h), (0, s - h, s, s - h), (h, 0, h, s), (s - h, 0, s - h, s)], h
    )


def _per_wall(walls: Walls, x):
    """Wall parameters shaped (N, 1, ...) to broadcast against points of shape x.shape."""
    shape = (-1,) + (1,) * jnp.ndim(x)
    return (walls.center[:, 0].reshape(shape), walls.center[:, 1].reshape(shape), walls.axis[:, 0].reshape(shape),
            walls.axis[:, 1].reshape(shape), walls.half_length.reshape(shape), walls.half_width.reshape(shape))


def _local(walls: Walls, x, y):
    """Coordinates of (x, y) in each wall's frame, (N, ...) each: along the axis, along the normal."""
    cx, cy, ax, ay, _, _ = _per_wall(walls, x)
    rx, ry = x - cx, y - cy
    return rx * ax + ry * ay, ry * ax - rx * ay


def wall_offsets(walls: Walls, x, y):
    """For points (x, y) of any shape S, per wall (N, *S): the offset (dx, dy) to the wall's
    closest point and the distance (0 inside)."""
    _, _, ax, ay, hl, hw = _per_wall(walls, x)
    u, v = _local(walls, x, y)
    du = jnp.clip(u, -hl, hl) - u
    dv = jnp.clip(v, -hw, hw) - v
    return du * ax - dv * ay, du * ay + dv * ax, jnp.sqrt(du * du + dv * dv)


def ray_distance(walls: Walls, x, y, cos_a, sin_a, max_range: float):
    """Distance from (x, y) along the unit direction (cos_a, sin_a) (all of one shape) to the first wall, or
    max_range if none is nearer. Slab test in each wall's frame; a ray starting inside a wall
    reads 0."""
    _, _, ax, ay, hl, hw = _per_wall(walls, x)
    u, v = _local(walls, x, y)
    du = cos_a * ax + sin_a * ay
    dv = sin_a * ax - cos_a * ay
    # A direction parallel to a slab gets a huge reciprocal instead of inf, so 0 * inf cannot
    # produce NaN; the slab test still decides correctly from the sign of the offset.
    inv_u = 1.0 / jnp.where(jnp.abs(du) < 1e-9, 1e-9, du)
    inv_v = 1.0 / jnp.where(jnp.abs(dv) < 1e-9, 1e-9, dv)
    tu1, tu2 = (-hl - u) * inv_u, (hl - u) * inv_u
    tv1, tv2 = (-hw - v) * inv_v, (hw - v) * inv_v
    t_near = jnp.maximum(jnp.minimum(tu1, tu2), jnp.minimum(tv1, tv2))
    t_far = jnp.minimum(jnp.maximum(tu1, tu2), jnp.maximum(tv1, tv2))
    t = jnp.where(t_far >= jnp.maximum(t_near, 0.0), jnp.maximum(t_near, 0.0), max_range)
    return jnp.minimum(jnp.min(t, axis=0), max_range)


def rasterize(walls: Walls, resolution: int, world_size: float, supersample: int = 1) -> np.ndarray:
    """Fraction of each pixel covered by walls (resolution, resolution), row = y, sampled at pixel
    centres (or on a supersample x supersample sub-grid per pixel)."""
    n = resolution * supersample
    c = (np.arange(n) + 0.5) * (world_size / n)
    px, py = np.meshgrid(c, c)  # py varies along rows
    inside = np.zeros((n, n), bool)
    for centre, axis, hl, hw in zip(*walls.fields()):
        rx, ry = px - centre[0], py - centre[1]
        u = rx * axis[0] + ry * axis[1]
        v = -rx * axis[1] + ry * axis[0]
        inside |= (np.abs(u) <= hl) & (np.abs(v) <= hw)
    return inside.reshape(resolution, supersample, resolution, supersample).mean(axis=(1, 3))


def read_pbm(path: str | Path) -> np.ndarray:
    """A binary (P4) or ASCII (P1) PBM file as a bool array, True = black (wall)."""
    data = Path(path).read_bytes()
    tokens: list[bytes] = []
    i = 0
    while len(tokens) < 3:
        while data[i : i + 1].isspace():
            i += 1
        if data[i : i + 1] == b"#":
            while data[i : i + 1] not in (b"\n", b""):
                i += 1
            continue
        start = i
        while not data[i : i + 1].isspace():
            i += 1
        tokens.append(data[start:i])
    magic, w, h = tokens[0], int(tokens[1]), int(tokens[2])
    body = data[i + 1 :]
    if magic == b"P4":
        rows = np.frombuffer(body[: ((w + 7) // 8) * h], np.uint8).reshape(h, -1)
        return np.unpackbits(rows, axis=1)[:, :w].astype(bool)
    if magic == b"P1":
        bits = [c for c in body.decode() if c in "01"]
        return np.array(bits[: w * h], dtype=int).reshape(h, w).astype(bool)
    raise ValueError(f"{path}: not a PBM file (magic {magic!r})")
