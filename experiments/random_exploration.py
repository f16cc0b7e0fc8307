"""How far uniform random cable commands move the robot, per floor contact model and hold time.

Raw-action PPO starts from a nearly random policy, so what it can discover first is what random
commands do. Each copy of the robot on the floor (from its settled state) gets new uniform
0..25 mm commands every ``hold`` steps (the raw preset holds each action 5 steps, 0.05 s) for
``--steps`` steps, and the run reports the platform's net horizontal displacement (mean and
largest over the copies) and its path length (sampled every 10 steps), in mm::

    python experiments/random_exploration.py \
        --out experiments/train/raw/smooth/random-exploration.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import robot_config, study_floor, tripod_scene

SAMPLE = 10  # steps between the path's samples


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["smooth", "projected"])
    p.add_argument("--holds", nargs="+", type=int, default=[1, 5, 20, 50])
    p.add_argument("--copies", type=int, default=16)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--out", default="runs/random_exploration.json")
    a = p.parse_args(argv)
    rows = []
    for model in a.models:
        sc = tripod_scene("tripod_coarse", config=robot_config(model),
                          floor=study_floor(model=model), dtype=jnp.float32)
        s0 = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (a.copies,) + v.shape),
                                    sc.settled)
        run = jax.jit(lambda s, c, sc=sc: fem.rollout(sc.body, sc.params, s, c, batched=True,
                                                      save_every=SAMPLE))
        start = np.asarray(sc.pose(sc.settled.x).position)[:2]
        position = jax.jit(jax.vmap(jax.vmap(lambda x, sc=sc: sc.pose(x).position)))
        for hold in a.holds:
            rng = np.random.default_rng(hold)
            u = rng.uniform(0, 25, (a.steps // hold, a.copies, 9)).repeat(hold, 0)
            _, traj = run(s0, jnp.asarray(u, jnp.float32))
            xy = np.asarray(position(traj.x))[:, :, :2]  # (steps / SAMPLE, copies, 2)
            net = np.linalg.norm(xy[-1] - start, axis=-1)
            path = np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum(0)
            row = {"model": model, "hold_steps": hold, "net_mm_mean": float(net.mean()),
                   "net_mm_max": float(net.max()), "path_mm_mean": float(path.mean())}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"copies": a.copies, "steps": a.steps, "sample_steps": SAMPLE,
                               "results": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
