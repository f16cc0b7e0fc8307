"""The robot's dynamics at the default CG iteration count against a converged solve (issue #17).

For the free robot (1 s, falling: its points relative to the node centroid) and the robot on
the floor (the projected contact, the scene default, and
the smooth contact), one copy runs the committed 0° gait of its friction model (the free robot:
the projected model's) from its settled state for ``--steps`` steps, float32, once per CG
iteration count (``--iters``; the last is the reference). Reported per count, against the
reference: the largest deviation over the first second (100 steps) and over the whole run of
the platform's centre and of each leg tip's centre (mm), also as a share of the reference's
largest travel of that point in the same window, the steps' relative residuals, and the
distance walked at the end. The reference run again from a start nudged by ``--nudge`` mm gives
the comparison's floor: a scene whose walk departs that far from a start moved by 1e-4 mm is
chaotic, and no CG count can follow the reference closer than that::

    python experiments/iteration_accuracy.py --out experiments/iteration_accuracy.json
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
from tripod.fem.types import TANGENTS
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene

POINTS = ("platform", "leg0_tip", "leg1_tip", "leg2_tip")
#: scene name → friction model (None: the free robot)
SCENES = {"free": None, "projected": "projected", "smooth": "smooth"}


def parse_solver(spec: str):
    """``"4"`` → ("element", 4); ``"warped:2"`` → ("warped", 2): a tangent and a CG count."""
    tangent, _, cg = spec.rpartition(":")
    tangent = tangent or "element"
    if tangent not in TANGENTS or not cg.isdigit() or int(cg) < 1:
        raise ValueError(f"--iters {spec!r}: [<tangent>:]<CG iterations >= 1>, tangent one of "
                         f"{list(TANGENTS)}")
    return tangent, int(cg)


def trajectory(model: str | None, cg: int, steps: int, nudge: float = 0.0,
               tangent: str = "element", element_kernel: str = "auto"):
    """(T + 1, 4, 3) centres of ``POINTS`` (mm), start first, for one scene, tangent and CG
    count, and the steps' relative residuals (T,); ``nudge`` (mm) moves every start node by
    that much along a fixed random direction (the round-off floor of the comparison);
    ``element_kernel`` is ``SimConfig.element_kernel``."""
    friction = model or "projected"
    cfg = robot_config(friction).replace(cg_iters=cg, tangent=tangent,
                                         element_kernel=element_kernel)
    floor = study_floor(model=model) if model else None
    sc = tripod_scene("tripod_coarse", config=cfg, floor=floor, dtype=jnp.float32)
    body = sc.body
    u = gait_commands(body.cable_names, steps, tuned_gait(0.0, model_gait_dir(friction)))
    s0 = sc.settled
    if nudge:
        d = np.random.default_rng(0).normal(size=s0.x.shape)
        s0 = s0.replace(x=s0.x + jnp.asarray(nudge * d / np.linalg.norm(d, axis=-1,
                                                                        keepdims=True),
                                             s0.x.dtype))
    _, traj = jax.jit(lambda s, c: fem.rollout(body, sc.params, s, c))(
        s0, jnp.asarray(u, jnp.float32))
    xs = np.concatenate([np.asarray(s0.x)[None], np.asarray(traj.x)])  # (T + 1, N, 3)
    if model is None:  # falling: positions relative to the node centroid
        xs = xs - xs.mean(1, keepdims=True)
    return (np.stack([xs[:, np.asarray(body.node_set(p))].mean(1) for p in POINTS], 1),
            np.asarray(traj.diag.residual))


def compare(traj, ref, window: int):
    dev = np.linalg.norm(traj[:window + 1] - ref[:window + 1], axis=-1).max(0)  # (4,)
    travel = np.linalg.norm(ref[:window + 1] - ref[0], axis=-1).max(0)
    return {p: {"deviation_mm": round(float(d), 4), "travel_mm": round(float(t), 2),
                "share_pct": round(float(100 * d / t), 3)}
            for p, d, t in zip(POINTS, dev, travel, strict=True)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--iters", nargs="+", default=["4", "8", "40"],
                   help="solvers, [<tangent>:]<CG iterations> (e.g. 4, warped:2); the last is "
                        "the reference")
    p.add_argument("--nudge", type=float, default=1e-4,
                   help="also run the reference from a start nudged by this much (mm; 0: not)")
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    p.add_argument("--out", default="runs/iteration_accuracy.json")
    a = p.parse_args(argv)
    if a.steps < 100:
        p.error("--steps must be >= 100")
    try:
        solvers = [parse_solver(s) for s in a.iters]
    except ValueError as e:
        p.error(str(e))
    rows = []
    for model in (SCENES[k] for k in a.scenes):
        t0 = time.perf_counter()
        steps = a.steps if model else 100  # the free robot falls: 1 s (4.9 m)
        last = solvers[-1]
        runs = {sv: trajectory(model, sv[1], steps, tangent=sv[0]) for sv in solvers}
        ref = runs[last][0]
        cases = [(sv, 0.0, runs[sv]) for sv in solvers[:-1]]
        if a.nudge:  # the reference from a nudged start: what no CG count can do better than
            cases.append((last, a.nudge, trajectory(model, last[1], steps, a.nudge, last[0])))
        for (tangent, cg), nudge, (traj, res) in cases:
            walked = np.linalg.norm(traj[-1, 0, :2] - traj[0, 0, :2])
            row = {"scene": "free robot" if model is None else f"floor, {model} contact",
                   "tangent": tangent, "cg_iters": cg, "start_nudge_mm": nudge,
                   "reference_tangent": last[0], "reference_cg_iters": last[1],
                   "first_second": compare(traj, ref, 100),
                   "whole_run": compare(traj, ref, steps), "steps": steps,
                   "residual_median": float(np.median(res)), "residual_max": float(res.max()),
                   "platform_moved_mm": round(float(walked), 2),
                   "reference_platform_moved_mm": round(float(np.linalg.norm(
                       ref[-1, 0, :2] - ref[0, 0, :2])), 2)}
            rows.append(row)
            worst = max(v["share_pct"] for v in row["first_second"].values())
            label = (f"{tangent} {cg:3d} it" + (f", start nudged {nudge:g} mm" if nudge else "")
                     + f" (against {last[0]} {last[1]})")
            print(f"{row['scene']:26s} {label}: first second worst {worst:.3f} % of travel; "
                  f"residual median {row['residual_median']:.1e} max {row['residual_max']:.1e}"
                  f"; moved {row['platform_moved_mm']} mm (reference "
                  f"{row['reference_platform_moved_mm']} mm)", flush=True)
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    out = {"mesh": "tripod_coarse", "dtype": "float32", "steps": a.steps, "gait": "0°",
           "results": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
