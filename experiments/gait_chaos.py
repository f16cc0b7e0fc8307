"""How chaotic is walking? The committed 0° gait on R copies whose settled start differs by
noise far below anything physical (``--noise`` mm, default 1e-4, about float32 resolution at
200 mm), for several solver/contact variants. Prints and saves the spread of the distance
walked after 250, 500 and 1,000 steps::

    python experiments/gait_chaos.py --out experiments/gaits/chaos-cpu-2core.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.fem.contact import Floor
from tripod.fem.types import Params
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import STUDY_FLOOR, robot_config, tripod_scene

#: name → (SimConfig overrides, Floor overrides, Params overrides[, tripod_scene overrides])
VARIANTS = {
    "lagged": ({}, {"friction_model": "lagged"}, {}),
    "lagged_cg_iters_12": ({"cg_iters": 12}, {"friction_model": "lagged"}, {}),
    "lagged_touchdown_slip_20": ({}, {"friction_model": "lagged",
                                      "touchdown_slip_speed": 20.0}, {}),
    "lagged_passes_1": ({}, {"friction_model": "lagged", "passes": 1}, {}),
    "lagged_friction_1": ({}, {"friction_model": "lagged"}, {"friction": 1.0}),
    "projected": ({}, {"friction_model": "projected"}, {}),
    "projected_cg_iters_12": ({"cg_iters": 12}, {"friction_model": "projected"}, {}),
    "projected_friction_1": ({}, {"friction_model": "projected"}, {"friction": 1.0}),
    "projected_node": ({}, {"friction_model": "projected"}, {}, {"contact_patches": "node"}),
    "smooth": ({}, {"friction_model": "smooth", "passes": 1}, {}),
    "smooth_100N": ({"max_cable_tension": 1.0e5}, {"friction_model": "smooth", "passes": 1}, {}),
}


def spread(variant: str, copies: int, steps: int, noise: float, direction: float, seed: int,
           gait_dir=None):
    cfg_kw, floor_kw, par_kw, *scene_kw = VARIANTS[variant]
    scene_kw = scene_kw[0] if scene_kw else {}
    floor = Floor(**{**{f: getattr(STUDY_FLOOR, f) for f in STUDY_FLOOR.__dataclass_fields__},
                     **floor_kw})
    sc = tripod_scene(config=robot_config(floor.friction_model).replace(**cfg_kw), floor=floor,
                      params=Params.create(dtype=jnp.float32, **par_kw), dtype=jnp.float32,
                      **scene_kw)
    body, s0 = sc.body, sc.settled
    gp = tuned_gait(direction, gait_dir or model_gait_dir(floor.friction_model))
    u = gait_commands(body.cable_names, steps, gp)
    u = np.repeat(u[:, None], copies, 1)
    rng = np.random.default_rng(seed)
    dx = rng.normal(0.0, noise, (copies,) + s0.x.shape).astype(np.float32)
    dx[0] = 0.0
    sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), s0)
    sb = sb.replace(x=sb.x + dx)
    t0 = time.perf_counter()
    _, traj = jax.jit(lambda s, u: fem.rollout(body, sc.params, s, u, batched=True,
                                               save_every=10))(sb, jnp.asarray(u, jnp.float32))
    pose = sc.pose(traj.x)
    pos = np.asarray(pose.position)[:, :, :2] - np.asarray(sc.pose(s0.x).position)[:2]
    tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2))
    r = np.deg2rad(direction)
    along = pos @ np.array([np.cos(r), np.sin(r)])  # (T/10, copies)
    out = {"variant": variant, "sim": {**cfg_kw, **floor_kw, **par_kw, **scene_kw},
           "max_cable_tension_mN": body.config.max_cable_tension, "wall_s": round(
        time.perf_counter() - t0, 1), "fell": int((tilt > 40.0).sum()),
        "max_tilt_deg": round(float(tilt.max()), 1)}
    for k in (250, 500, 1000):
        if k <= steps:
            a = along[k // 10 - 1]
            out[f"along_{k}"] = {"nominal": round(float(a[0]), 2), "min": round(float(a.min()), 2),
                                 "max": round(float(a.max()), 2), "std": round(float(a.std()), 2)}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--noise", type=float, default=1e-4)
    p.add_argument("--direction", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gait-dir", default=None,
                   help="searched gaits to walk (default: the shipped gaits of the variant's "
                        "friction model, tripod/robot/gaits[/smooth])")
    p.add_argument("--out", default="runs/gait_chaos.json")
    a = p.parse_args(argv)
    res = []
    for v in a.variants:
        r = spread(v, a.copies, a.steps, a.noise, a.direction, a.seed, a.gait_dir)
        print(json.dumps(r), flush=True)
        res.append(r)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"copies": a.copies, "noise_mm": a.noise, "steps": a.steps,
                               "direction_deg": a.direction, "gait_dir": a.gait_dir,
                               "results": res}, indent=1))


if __name__ == "__main__":
    main()
