"""Compile time and speed of two formulations of the HardMaze time step (diagnostic).

library     the library's: walls as an array axis with min/any reductions, MLP inputs added one by one
unrolled    loops over walls and MLP units unrolled at trace time (purely elementwise)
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


def unrolled_contacts(robot, walls, pose):
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    hit = left = right = jnp.bool_(False)
    for cx, cy, ax, ay, hl, hw in walls.rows():
        rx, ry = pose.x - cx, pose.y - cy
        u, v = rx * ax + ry * ay, ry * ax - rx * ay
        du, dv = jnp.clip(u, -hl, hl) - u, jnp.clip(v, -hw, hw) - v
        dx, dy = du * ax - dv * ay, du * ay + dv * ax
        dist = jnp.sqrt(du * du + dv * dv)
        t = dist < robot.radius
        fwd, side = dx * c + dy * s, dy * c - dx * s
        ch = jnp.clip(dist / robot.radius, 0.0, 1.0)
        lim = (ch - jnp.sqrt(1 - ch * ch)) * jnp.maximum(dist, 1e-6)
        hit, right, left = hit | t, right | (t & (fwd + side > lim)), left | (t & (fwd - side > lim))
    return hit, left, right


def unrolled_lasers(robot, walls, pose):
    out = []
    for deg in robot.laser_angles_deg:
        a = pose.theta + math.radians(deg)
        c, s = jnp.cos(a), jnp.sin(a)
        best = jnp.float32(robot.laser_range)
        for cx, cy, ax, ay, hl, hw in walls.rows():
            rx, ry = pose.x - cx, pose.y - cy
            u, v = rx * ax + ry * ay, ry * ax - rx * ay
            du, dv = c * ax + s * ay, s * ax - c * ay
            iu = 1.0 / jnp.where(jnp.abs(du) < 1e-9, 1e-9, du)
            iv = 1.0 / jnp.where(jnp.abs(dv) < 1e-9, 1e-9, dv)
            t1, t2, t3, t4 = (-hl - u) * iu, (hl - u) * iu, (-hw - v) * iv, (hw - v) * iv
            tn = jnp.maximum(jnp.minimum(t1, t2), jnp.minimum(t3, t4))
            tf = jnp.minimum(jnp.maximum(t1, t2), jnp.maximum(t3, t4))
            best = jnp.where(tf >= jnp.maximum(tn, 0.0), jnp.minimum(best, jnp.maximum(tn, 0.0)), best)
        out.append(best)
    return jnp.stack(out)


def unrolled_mlp(self, params, obs, t=None):
    x = [obs[i] for i in range(self.layer_sizes[0])]
    for (w, b), n in zip(params, self.layer_sizes[1:]):
        x = [jnp.tanh(0.5 * (sum(x[i] * w[i, j] for i in range(len(x))) + b)) for j in range(n)]
    return jnp.stack(x)


def main():
    variant, batch = sys.argv[1], int(sys.argv[2])
    T = int(sys.argv[3]) if len(sys.argv) > 3 else 2000
    if variant == "unrolled":
        fastsim.contacts = unrolled_contacts
        fastsim.lasers = unrolled_lasers
        envs.controllers.MLPController.__call__ = unrolled_mlp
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
