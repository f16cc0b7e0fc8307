"""Walk the tuned gaits (default: the four searched directions) for 1,000 steps (10 s) at
once; print and save distance along the direction, sideways drift, max |roll|/|pitch| (JSON)::

    python experiments/gait_check.py --out experiments/gaits/check.json
    # the 8 directions the three-fold symmetry adds, merged into the committed check:
    python experiments/gait_check.py --robust 8 --directions 30 60 120 150 210 240 300 330 \
        --merge --out tripod/robot/gaits/check-robust.json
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
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def walk(directions=(0.0, 90.0, 180.0, 270.0), steps: int = 1000, mesh="tripod_coarse",
         robust: int = 1, spread: float = 0.1, gait_dir=None, passes: int = 2,
         model: str | None = None, tension="scene"):
    """Per direction: along (mm), side (mm), max tilt (deg), finite, gait parameters.

    With ``robust`` = R > 1 every gait also runs on R copies whose friction μ is spread
    evenly over ±``spread``/2 around the study's (the stick–slip motion is chaotic, so one
    run's distance is one sample); ``along_mm`` etc. are then the nominal copy's and
    ``robust`` holds the min / mean / max over the R copies. ``model``: the floor's friction
    model (default: by ``passes``); ``tension``: the cables' force limit (mN, None: unbounded,
    ``"scene"``: the scene's for the model).
    """
    floor = study_floor(passes, model)
    cfg = robot_config(floor.friction_model)
    if tension != "scene":
        cfg = cfg.replace(max_cable_tension=tension)
    sc = tripod_scene(mesh, config=cfg, floor=floor, dtype=jnp.float32)
    body, s0 = sc.body, sc.settled
    gait_dir = gait_dir or model_gait_dir(floor.friction_model)
    gps = [tuned_gait(d, gait_dir) for d in directions]
    nd = len(gps)
    u = np.stack([gait_commands(body.cable_names, steps, g) for g in gps], 1)
    scale = np.ones(1) if robust <= 1 else np.concatenate(
        [[1.0], 1.0 + spread * (np.linspace(0, 1, robust - 1) - 0.5)])
    nr = len(scale)
    u = np.repeat(u, nr, axis=1)  # (T, nd·nr): direction-major
    mu = jnp.asarray(np.tile(scale, nd) * float(sc.params.friction), jnp.float32)
    params = sc.params.replace(friction=mu)
    sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nd * nr,) + x.shape), s0)
    _, traj = jax.jit(lambda s, u: fem.rollout(body, params, s, u, batched=True,
                                               save_every=10))(sb, jnp.asarray(u, jnp.float32))
    pose = sc.pose(traj.x)
    p0 = np.asarray(sc.pose(s0.x).position)
    pos = (np.asarray(pose.position) - p0).reshape(-1, nd, nr, 3)
    tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2)).reshape(nd, nr)
    out = []
    for j, d in enumerate(directions):
        r = np.deg2rad(d)
        along = pos[-1, j, :, 0] * np.cos(r) + pos[-1, j, :, 1] * np.sin(r)
        side = -pos[-1, j, :, 0] * np.sin(r) + pos[-1, j, :, 1] * np.cos(r)
        res = {"direction_deg": d, "along_mm": float(along[0]), "side_mm": float(side[0]),
               "max_tilt_deg": float(tilt[j, 0]), "finite": bool(np.isfinite(pos).all()),
               "gait": dataclasses.asdict(gps[j])}
        if nr > 1:
            res["robust"] = {"copies": nr, "friction_scale": scale.tolist(),
                             "along_mm": {"min": float(along.min()), "mean": float(along.mean()),
                                          "max": float(along.max())},
                             "side_abs_mm_max": float(np.abs(side).max()),
                             "max_tilt_deg": float(tilt[j].max()),
                             "fell": int((tilt[j] > 40.0).sum())}
        out.append(res)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--directions", type=float, nargs="+", default=[0.0, 90.0, 180.0, 270.0])
    p.add_argument("--merge", action="store_true",
                   help="keep the other directions already in --out (same steps and robust)")
    p.add_argument("--out", default="runs/gait_check.json")
    p.add_argument("--robust", type=int, default=1,
                   help="also run R copies per gait with friction spread ±5 %%")
    p.add_argument("--gait-dir", default=None,
                   help="gait JSON folder (default: the shipped gaits of the friction model, "
                        "tripod/robot/gaits[/smooth])")
    p.add_argument("--passes", type=int, default=2,
                   help="contact solves per step (Floor); 1 = the lagged friction model")
    p.add_argument("--friction-model", default=None,
                   help="Floor.friction_model (default: by --passes)")
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="cable force limit (mN; 0 = unbounded, SOFA's); default: the scene's "
                        "for the friction model")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    model = study_floor(a.passes, a.friction_model).friction_model
    tension = (robot_config(model).max_cable_tension if a.max_cable_tension is None
               else a.max_cable_tension or None)
    res = walk(tuple(a.directions), steps=a.steps, robust=a.robust, gait_dir=a.gait_dir,
               passes=a.passes, model=a.friction_model, tension=tension)
    for r in res:
        print(f"{r['direction_deg']:5.0f}°: along {r['along_mm']:7.1f} mm, side "
              f"{r['side_mm']:7.1f} mm, max tilt {r['max_tilt_deg']:5.1f}°")
        if "robust" in r:
            q = r["robust"]
            print(f"       {q['copies']} copies (μ ±5 %): along min {q['along_mm']['min']:.1f} "
                  f"mean {q['along_mm']['mean']:.1f} max {q['along_mm']['max']:.1f} mm, "
                  f"|side| ≤ {q['side_abs_mm_max']:.1f}, tilt ≤ {q['max_tilt_deg']:.1f}°, "
                  f"fell {q['fell']}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"steps": a.steps, "robust": a.robust, "passes": a.passes,
           "friction_model": a.friction_model, "max_cable_tension_mN": tension,
           "wall_s": time.perf_counter() - t0, "results": res}
    if a.merge and out.exists():
        old = json.loads(out.read_text())
        # checks written before these keys existed ran on the scene's defaults
        was = {"friction_model": None,
               "max_cable_tension_mN": robot_config("projected").max_cable_tension}
        for k in ("steps", "robust", "passes", "friction_model", "max_cable_tension_mN"):
            if old.get(k, was.get(k)) != doc[k]:
                raise SystemExit(f"--merge: {out} has {k}={old.get(k, was.get(k))}, this run "
                                 f"{doc[k]}")
        new = {round(r["direction_deg"]) % 360 for r in res}
        doc["results"] = sorted([r for r in old["results"]
                                 if round(r["direction_deg"]) % 360 not in new] + res,
                                key=lambda r: r["direction_deg"])
        doc["wall_s"] = {"previous": old["wall_s"], "this": doc["wall_s"]}
    out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
