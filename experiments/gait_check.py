"""Walk the tuned gait in the four directions for 1,000 steps (10 s) at once; print and save
distance along the direction, sideways drift, max |roll|/|pitch| (JSON)::

    python experiments/gait_check.py --out experiments/gaits/check.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.gait import gait_commands, tuned_gait
from tripod.scenes import tripod_scene


def walk(directions=(0.0, 90.0, 180.0, 270.0), steps: int = 1000, mesh="tripod_coarse"):
    """Per direction: along (mm), side (mm), max tilt (deg), finite, gait parameters."""
    sc = tripod_scene(mesh, dtype=jnp.float32)
    body, s0 = sc.body, sc.settled
    gps = [tuned_gait(d) for d in directions]
    u = np.stack([gait_commands(body.cable_names, steps, g) for g in gps], 1)
    sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(gps),) + x.shape), s0)
    _, traj = jax.jit(lambda s, u: fem.rollout(body, sc.params, s, u, batched=True,
                                               save_every=10))(sb, jnp.asarray(u, jnp.float32))
    pose = sc.pose(traj.x)
    p0 = np.asarray(sc.pose(s0.x).position)
    pos = np.asarray(pose.position) - p0
    tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2))
    out = []
    for j, d in enumerate(directions):
        r = np.deg2rad(d)
        along = float(pos[-1, j, 0] * np.cos(r) + pos[-1, j, 1] * np.sin(r))
        side = float(-pos[-1, j, 0] * np.sin(r) + pos[-1, j, 1] * np.cos(r))
        out.append({"direction_deg": d, "along_mm": along, "side_mm": side,
                    "max_tilt_deg": float(tilt[j]), "finite": bool(np.isfinite(pos).all()),
                    "gait": dataclasses.asdict(gps[j])})
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--out", default="runs/gait_check.json")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    res = walk(steps=a.steps)
    for r in res:
        print(f"{r['direction_deg']:5.0f}°: along {r['along_mm']:7.1f} mm, side "
              f"{r['side_mm']:7.1f} mm, max tilt {r['max_tilt_deg']:5.1f}°")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"steps": a.steps, "wall_s": time.perf_counter() - t0,
                               "results": res}, indent=1))


if __name__ == "__main__":
    main()
