"""Where the distance walked jumps: ``walk_gradient.py``'s central difference in E at
h = 1 kPa is off by a jump of the distance walked in 200 steps (float64, the smooth contact,
the 90° gait). This bisects E over the difference's interval to a width of ``--width`` kPa,
then runs the two ends step by step and reports the first step at which they part, and what
the step decided differently there: the cables held at the force limit (their reported tension
is exactly the limit), cables over it (the first step above it), the floor's contact nodes
(nonzero contact force), the target-speed clamp's active cables and the nodes whose contact
stiffness selects the roaming slots::

    python experiments/walk_jump.py --out experiments/gaits/smooth/walk-jump.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--friction-model", default="smooth")
    p.add_argument("--direction", type=float, default=90.0)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--h", type=float, default=1.0, help="half-width of the E interval (kPa)")
    p.add_argument("--width", type=float, default=1e-9, help="bisection's end width (kPa)")
    p.add_argument("--part-mm", type=float, default=1e-8,
                   help="node distance (mm) from which the two ends count as parted")
    p.add_argument("--out", default="runs/walk_jump.json")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    cfg = robot_config(a.friction_model)
    sc = tripod_scene(config=cfg, floor=study_floor(model=a.friction_model), dtype=jnp.float64)
    body, s0 = sc.body, sc.settled
    gp = tuned_gait(a.direction, model_gait_dir(a.friction_model))
    r = np.deg2rad(a.direction)
    fwd = jnp.asarray([np.cos(r), np.sin(r)])
    p0 = sc.pose(s0.x).position[:2]
    u = jnp.asarray(gait_commands(body.cable_names, a.steps, gp), jnp.float64)
    E0 = float(sc.params.E)

    def dist(E, save_every):
        fin, _ = fem.rollout(body, sc.params.replace(E=E), s0, u, save_every=save_every)
        return (sc.pose(fin.x).position[:2] - p0) @ fwd

    @jax.jit
    def traj(E):
        _, tr = fem.rollout(body, sc.params.replace(E=E), s0, u)
        return tr

    # one program for the bisection and the step-by-step look (the trajectory's): round-off
    # differs between programs and moves the jump by more than the bisection's width
    def walked(E):
        return float((sc.pose(traj(E).x[-1]).position[:2] - p0) @ fwd)

    g = float(jax.jit(jax.grad(dist), static_argnums=1)(E0, a.steps))
    f = {e: float(walked(e)) for e in (E0 - a.h, E0 - 0.1 * a.h, E0, E0 + 0.1 * a.h, E0 + a.h)}
    es = sorted(f)
    # the sub-interval whose change departs most from the derivative's
    off = [abs(f[hi] - f[lo] - g * (hi - lo)) for lo, hi in zip(es, es[1:], strict=False)]
    i = int(np.argmax(off))
    lo, hi = es[i], es[i + 1]
    flo, fhi = f[lo], f[hi]
    while hi - lo > a.width:
        mid = 0.5 * (lo + hi)
        fm = float(walked(mid))
        if abs(fm - flo - g * (mid - lo)) > abs(fhi - fm - g * (hi - mid)):
            hi, fhi = mid, fm
        else:
            lo, flo = mid, fm
    jump = fhi - flo - g * (hi - lo)
    print(f"jump of {jump:.6g} mm between E = {lo:.12f} and {hi:.12f} kPa", flush=True)
    ta, tb = traj(lo), traj(hi)
    tmax = body.config.max_cable_tension
    dx = np.abs(np.asarray(ta.x) - np.asarray(tb.x)).max(axis=(1, 2))  # (T,)
    # the two ends differ by ~1e-11 mm (E's effect over the width) until the jump: the first
    # step whose difference is far above that is where they part
    part = int(np.argmax(dx > a.part_mm))

    def decisions(tr, t):
        ten = np.asarray(tr.tension[t])
        con = np.asarray(tr.contact[t])
        return {"held": np.isclose(np.abs(ten), tmax, rtol=1e-12, atol=0.0).tolist(),
                "over_limit": (np.abs(ten) > tmax * (1 + 1e-12)).tolist(),
                "contact_nodes": int(np.sum(np.any(con != 0.0, axis=-1))),
                "tension_mN": ten.round(3).tolist()}

    rows = []
    for t in range(max(part - 2, 0), min(part + 3, a.steps)):
        da, db = decisions(ta, t), decisions(tb, t)
        con_a = np.any(np.asarray(ta.contact[t]) != 0.0, -1)
        con_b = np.any(np.asarray(tb.contact[t]) != 0.0, -1)
        rows.append({"step": t, "max_dx_mm": float(dx[t]), "lo": da, "hi": db,
                     "held_differs": da["held"] != db["held"],
                     "over_limit_differs": da["over_limit"] != db["over_limit"],
                     "contact_nodes_differ": int(np.sum(con_a != con_b))})
        print(json.dumps({k: v for k, v in rows[-1].items() if k not in ("lo", "hi")}),
              flush=True)
    out = {"friction_model": a.friction_model, "direction_deg": a.direction, "steps": a.steps,
           "E0": E0, "grad_mm_per_kPa": g, "f_at": {f"{k:.6f}": v for k, v in f.items()},
           "interval_kPa": [lo, hi], "jump_mm": jump, "parting_step": part,
           "max_dx_mm_per_step": dx.tolist(), "around_parting": rows}
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
