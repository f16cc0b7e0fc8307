"""What residual the default solver leaves on each committed mesh (``State.diag``).

Each scene runs 100 steps under gravity with cable commands (the leg: a 0 → 10 mm ramp on one
cable; the robot: new uniform 0..25 mm commands every 20 steps from its settled state), with
the scene's default solver settings, and reports the largest and median relative residual of
the steps, the largest cable length error and the CG iterations per step (``diag``). With
``--tol``, the same runs again in the tolerance mode at each tolerance (``cg_tol``, from the
default count up to ``--max-iters``): what each mesh needs to converge::

    python experiments/solver_residuals.py --tol 1e-4 1e-5 --out experiments/solver_residuals.json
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
from tripod.robot.scenes import leg_scene, study_floor, tripod_scene

STEPS = 100


def _scenes():
    yield "leg_coarse", "leg", lambda: leg_scene("leg_coarse", dtype=jnp.float32)
    yield "leg_fine", "leg", lambda: leg_scene("leg_fine", dtype=jnp.float32)
    yield "tripod_coarse", "free", lambda: tripod_scene("tripod_coarse", floor=None,
                                                        dtype=jnp.float32)
    yield "tripod_coarse", "floor (projected)", lambda: tripod_scene("tripod_coarse",
                                                                     dtype=jnp.float32)
    yield "tripod_coarse", "floor (smooth)", lambda: tripod_scene(
        "tripod_coarse", floor=study_floor(model="smooth"), dtype=jnp.float32)
    yield "tripod_fine", "floor (projected)", lambda: tripod_scene("tripod_fine",
                                                                   dtype=jnp.float32)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tol", nargs="*", type=float, default=[],
                   help="also run in the tolerance mode at these relative residuals")
    p.add_argument("--max-iters", type=int, default=500, help="the tolerance mode's cap")
    p.add_argument("--out", default="runs/solver_residuals.json")
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for mesh, scene, build in _scenes():
        sc = build()
        if scene == "leg":
            u = np.zeros((STEPS, 3), np.float32)
            u[:, 0] = np.linspace(0.0, 10.0, STEPS)
            s0 = fem.init_state(sc.body)
        else:
            u = np.repeat(rng.uniform(0, 25, (STEPS // 20, 9)), 20, 0).astype(np.float32)
            s0 = sc.settled
        for tol in [sc.body.config.cg_tol, *a.tol]:
            t0 = time.perf_counter()
            body = sc.body.replace(config=dataclasses.replace(
                sc.body.config, cg_tol=tol, cg_max_iters=a.max_iters))
            _, traj = jax.jit(fem.rollout)(body, sc.params, s0, jnp.asarray(u))
            res = np.asarray(traj.diag.residual)
            its = np.asarray(traj.diag.cg_iterations)
            row = {"mesh": mesh, "scene": scene, "nodes": body.n_nodes, "tets": body.n_tets,
                   "preconditioner": ("dense" if body.dense_precond else "two_level"
                                      if body.precond_coarse.shape[1] else "block_jacobi"),
                   "cg_iters": body.config.cg_iters, "cg_tol": tol,
                   "residual_max": float(res.max()), "residual_median": float(np.median(res)),
                   "cg_iterations_per_step_mean": float(its.mean()),
                   "cg_iterations_per_step_max": float(its.max()),
                   "cable_error_max_mm": float(np.asarray(traj.diag.cable_error).max()),
                   "finite": bool(np.isfinite(np.asarray(traj.x)).all()),
                   "wall_s": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"steps": STEPS, "max_iters": a.max_iters, "results": rows},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
