"""The smooth contact's friction outside Coulomb's cone, with one and two solves per step.

Random cable commands (uniform 0..25 mm, redrawn every ``--hold`` steps) on the robot
(``tripod_coarse``, float32, the smooth floor with its defaults), ``--copies`` copies from the
settled state for ``--steps`` steps, once per ``Floor.friction_passes`` value. Reports the
friction impulse outside the cone at each node's own normal force, pooled over every node,
step and copy (``Σ max(0, |f_t| − μ fₙ) / Σ |f_t|``: the sum behind
``Diagnostics.friction_excess``), the mean friction and normal force over the weight, the
largest solver residual, and how far the copies' platforms moved.

    python experiments/friction_passes.py --hold 1 5 \
        --out experiments/bench/friction-passes/cone.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def measure(passes: int, hold: int, copies: int, steps: int, seed: int) -> dict:
    floor = dataclasses.replace(study_floor(model="smooth"), friction_passes=passes)
    sc = tripod_scene("tripod_coarse", config=robot_config("smooth"), floor=floor,
                      dtype=jnp.float32)
    s0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), sc.settled)
    draws = np.random.default_rng(seed).uniform(0.0, 25.0, (-(-steps // hold), copies, 9))
    u = jnp.asarray(np.repeat(draws, hold, 0)[:steps], jnp.float32)
    fin, traj = jax.jit(lambda s, c: fem.rollout(sc.body, sc.params, s, c, batched=True))(s0, u)
    f = np.asarray(traj.contact, np.float64)  # (T, B, N, 3)
    mu = float(sc.params.friction)
    fn, ft = f[..., 2], np.linalg.norm(f[..., :2], axis=-1)
    over = np.maximum(ft - mu * np.maximum(fn, 0.0), 0.0)
    weight = float(sc.params.mass) * 9810.0
    moved = np.linalg.norm(np.asarray(fin.x - s0.x, np.float64)[..., :2].mean(1), axis=-1)
    return {"friction_passes": passes, "hold_steps": hold, "copies": copies, "steps": steps,
            "beyond_cone": float(over.sum() / ft.sum()),
            "friction_over_weight": float(ft.sum(-1).mean() / weight),
            "normal_over_weight": float(fn.sum(-1).mean() / weight),
            "residual_max": float(np.max(np.asarray(traj.diag.residual))),
            "cg_iterations_per_step": float(np.mean(np.asarray(traj.diag.cg_iterations))),
            "moved_mm_median": float(np.median(moved)),
            "finite": bool(np.all(np.isfinite(np.asarray(fin.x))))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hold", type=int, nargs="+", default=[1, 5],
                   help="steps each random command is held")
    p.add_argument("--copies", type=int, default=16)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="JSON file")
    a = p.parse_args(argv)
    rows = []
    for hold in a.hold:
        for passes in (1, 2):
            r = measure(passes, hold, a.copies, a.steps, a.seed)
            rows.append(r)
            print(json.dumps(r))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
