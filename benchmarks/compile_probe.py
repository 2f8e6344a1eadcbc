"""Compile time and speed of two formulations of the HardMaze time step (diagnostic).

unrolled    the library's: loops over walls and MLP units unrolled at trace time (elementwise)
vectorized  walls as an array axis with min/any reductions, MLP as broadcast-multiply-sum
  python benchmarks/compile_probe.py VARIANT BATCH [T]
"""
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
from envs import fastsim  # noqa: E402
from envs.base import evaluate  # noqa: E402


def vectorized_contacts(robot, walls, pose):
    rx = pose.x - walls.center[:, 0]
    ry = pose.y - walls.center[:, 1]
    ax, ay = walls.axis[:, 0], walls.axis[:, 1]
    u, v = rx * ax + ry * ay, ry * ax - rx * ay
    du = jnp.clip(u, -walls.half_length, walls.half_length) - u
    dv = jnp.clip(v, -walls.half_width, walls.half_width) - v
    dx, dy = du * ax - dv * ay, du * ay + dv * ax
    dist = jnp.sqrt(du * du + dv * dv)
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    touching = dist < robot.radius
    fwd, side = dx * c + dy * s, dy * c - dx * s
    ch = jnp.clip(dist / robot.radius, 0.0, 1.0)
    limit = (ch - jnp.sqrt(1 - ch * ch)) * jnp.maximum(dist, 1e-6)
    return jnp.any(touching), jnp.any(touching & (fwd - side > limit)), jnp.any(touching & (fwd + side > limit))


def vectorized_lasers(robot, walls, pose):
    a = pose.theta + jnp.deg2rad(jnp.asarray(robot.laser_angles_deg, jnp.float32))
    c, s = jnp.cos(a)[:, None], jnp.sin(a)[:, None]
    rx = pose.x - walls.center[:, 0]
    ry = pose.y - walls.center[:, 1]
    ax, ay = walls.axis[:, 0], walls.axis[:, 1]
    u, v = rx * ax + ry * ay, ry * ax - rx * ay
    du, dv = c * ax + s * ay, s * ax - c * ay
    iu = 1.0 / jnp.where(jnp.abs(du) < 1e-9, 1e-9, du)
    iv = 1.0 / jnp.where(jnp.abs(dv) < 1e-9, 1e-9, dv)
    hl, hw = walls.half_length, walls.half_width
    t1, t2, t3, t4 = (-hl - u) * iu, (hl - u) * iu, (-hw - v) * iv, (hw - v) * iv
    tn = jnp.maximum(jnp.minimum(t1, t2), jnp.minimum(t3, t4))
    tf = jnp.minimum(jnp.maximum(t1, t2), jnp.maximum(t3, t4))
    t = jnp.where(tf >= jnp.maximum(tn, 0.0), jnp.maximum(tn, 0.0), robot.laser_range)
    return jnp.minimum(t.min(-1), robot.laser_range)


def vectorized_mlp(self, params, obs, t=None):
    x = obs
    for w, b in params:
        x = jnp.tanh(0.5 * ((x[:, None] * w).sum(0) + b))
    return x


def main():
    variant, batch = sys.argv[1], int(sys.argv[2])
    T = int(sys.argv[3]) if len(sys.argv) > 3 else 2000
    if variant == "vectorized":
        fastsim.contacts = vectorized_contacts
        fastsim.lasers = vectorized_lasers
        envs.controllers.MLPController.__call__ = vectorized_mlp
    env = envs.make_env("hardmaze", episode_length=T)
    f = jax.jit(lambda g: evaluate(env, g).descriptor)
    g = jax.random.normal(jax.random.key(0), (batch, 63))
    t = time.perf_counter()
    compiled = f.lower(g).compile()
    comp = time.perf_counter() - t
    jax.block_until_ready(compiled(g))
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(compiled(g))
        ts.append(time.perf_counter() - t)
    dt = sorted(ts)[2]
    fusions = compiled.as_text().count(" fusion(")
    print(f"RESULT {variant:<11} batch {batch:>6} T {T}: compile {comp:6.1f} s  {dt*1e3:8.2f} ms  "
          f"{batch*T/dt:.3e} steps/s  {dt/T*1e6:.2f} us/step  fusions {fusions}", flush=True)


if __name__ == "__main__":
    main()
