"""Gradients through walking: the distance the robot's platform travels along a gait's
direction in T steps, differentiated with respect to the cable commands (a random direction in
command space), E and μ, against central differences in float64; then the gradient's norm as
the horizon grows. Each central difference also counts the (step, cable) pairs held at the
cables' force limit in one of its two runs and not the other (``limit_switches``: the limit is
the step's one discrete decision; a difference straddling a switch is off by its jump).
Written for the smooth contact (``Floor.friction_model = "smooth"``), whose
step is smooth in the state; ``--friction-model projected`` runs the constraint model for
comparison (piecewise smooth: finite differences straddle its jumps)::

    python experiments/walk_gradient.py --out experiments/gaits/smooth/walk-gradient.json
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
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--friction-model", default="smooth")
    p.add_argument("--gait-dir", default=None,
                   help="gait JSON folder (default: the shipped gaits of the friction model)")
    p.add_argument("--direction", type=float, default=90.0)
    p.add_argument("--steps", type=int, default=200, help="horizon of the FD check")
    p.add_argument("--horizons", type=int, nargs="+", default=[100, 200, 500, 1000])
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="cable force limit (mN; 0 = unbounded); default: the scene's")
    p.add_argument("--roaming-slots", type=int, default=None,
                   help="preconditioner slots for contacts off the feet (default: the scene's)")
    p.add_argument("--cg-iters", type=int, default=None, help="default: the scene's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/walk_gradient.json")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    cfg = robot_config(a.friction_model)
    if a.max_cable_tension is not None:
        cfg = cfg.replace(max_cable_tension=a.max_cable_tension or None)
    if a.cg_iters is not None:
        cfg = cfg.replace(cg_iters=a.cg_iters)
    sc = tripod_scene(config=cfg, floor=study_floor(model=a.friction_model), dtype=jnp.float64,
                      roaming_slots=a.roaming_slots)
    body, s0 = sc.body, sc.settled
    gp = tuned_gait(a.direction, a.gait_dir or model_gait_dir(a.friction_model))
    r = np.deg2rad(a.direction)
    fwd = jnp.asarray([np.cos(r), np.sin(r)])
    p0 = sc.pose(s0.x).position[:2]
    rng = np.random.default_rng(a.seed)

    def make(steps):
        u0 = jnp.asarray(gait_commands(body.cable_names, steps, gp), jnp.float64)
        du = jnp.asarray(rng.normal(0.0, 1.0, u0.shape))  # a direction in command space
        du = du / jnp.linalg.norm(du)

        def walked(eps_u, E, mu):
            u = jnp.clip(u0 + eps_u * du, 0.0, 25.0)
            par = sc.params.replace(E=E, friction=mu)
            fin, _ = fem.rollout(body, par, s0, u, save_every=steps)
            return (sc.pose(fin.x).position[:2] - p0) @ fwd

        def at_limit(eps_u, E, mu):  # (T, C): the cables the step held at the force limit
            u = jnp.clip(u0 + eps_u * du, 0.0, 25.0)
            par = sc.params.replace(E=E, friction=mu)
            _, tr = fem.rollout(body, par, s0, u)
            tmax = body.config.max_cable_tension
            return (jnp.abs(tr.tension) >= tmax * (1 - 1e-6) if tmax
                    else jnp.zeros(tr.tension.shape, bool))

        return walked, at_limit

    args = (0.0, float(sc.params.E), float(sc.params.friction))
    # central differences at three steps each (mm of command, kPa, μ): a step large enough to
    # straddle a switch of the cables' force limit (which cable is held) is off by the jump
    steps_fd = ((1e-3, 1e-4, 1e-5), (1.0, 0.1, 0.01), (1e-4, 1e-5, 1e-6))
    walked, at_limit = make(a.steps)
    f, held = jax.jit(walked), jax.jit(at_limit)
    t0 = time.perf_counter()
    grads = jax.jit(jax.grad(walked, argnums=(0, 1, 2)))(*args)
    rows = []
    for name, g, hs, i in zip(("commands", "E", "mu"), grads, steps_fd, range(3), strict=True):
        for h in hs:
            hi, lo = list(args), list(args)
            hi[i] += h
            lo[i] -= h
            fd = float((f(*hi) - f(*lo)) / (2 * h))
            # (step, cable) pairs at the force limit in one of the two runs and not the other:
            # the limit is decided from the last step's tension, a switch inside the FD step
            switches = int(np.sum(np.asarray(held(*hi)) != np.asarray(held(*lo))))
            rows.append({"wrt": name, "grad": float(g), "central_difference": fd, "step": h,
                         "rel_err": abs(float(g) - fd) / max(abs(fd), 1e-30),
                         "limit_switches": switches})
            print(json.dumps(rows[-1]), flush=True)
    out = {"friction_model": a.friction_model, "direction_deg": a.direction,
           "max_cable_tension_mN": cfg.max_cable_tension, "cg_iters": cfg.cg_iters,
           "roaming_slots": sc.body.contact_roaming_slots,
           "limit_pairs": int(np.sum(np.asarray(held(*args)))),
           "gait": gp.__dict__, "steps": a.steps, "distance_mm": float(f(*args)),
           "fd_check": rows, "fd_wall_s": round(time.perf_counter() - t0, 1), "horizon": []}
    for t in a.horizons:
        u0 = jnp.asarray(gait_commands(body.cable_names, t, gp), jnp.float64)

        def dist(u, E, mu, t=t):
            par = sc.params.replace(E=E, friction=mu)
            fin, _ = fem.rollout(body, par, s0, u, save_every=t)
            return (sc.pose(fin.x).position[:2] - p0) @ fwd

        t0 = time.perf_counter()
        val, g = jax.jit(jax.value_and_grad(dist, argnums=(0, 1, 2)))(u0, *args[1:])
        gu = np.asarray(g[0])
        row = {"steps": t, "distance_mm": float(val),
               "grad_commands_norm": float(np.linalg.norm(gu)),  # mm per mm, all T × 9
               "grad_commands_max": float(np.abs(gu).max()),
               "d_E": float(g[1]), "d_mu": float(g[2]),
               "finite": bool(np.isfinite(gu).all() and np.isfinite(float(g[1]))
                              and np.isfinite(float(g[2]))),
               "wall_s": round(time.perf_counter() - t0, 1)}
        out["horizon"].append(row)
        print(json.dumps(row), flush=True)
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
