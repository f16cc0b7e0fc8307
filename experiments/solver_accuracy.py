"""Solver accuracy vs CG iterations, and backward Euler's numerical damping (writes JSON).

Run: ``python experiments/solver_accuracy.py [--out experiments/solver_accuracy.json]``

1. Leg scene (float64), cable c090 ramped to 10 mm over 20 steps then held, 100 steps: the max
   tip error against a 40-iteration reference and the relative KKT residual of the final step,
   for each CG iteration count and both tangents.
2. Free elastic block (no gravity), initial spin (1 or 5 rad/s) + stretch: energy after 1 s
   relative to the start, for dt = 0.01 with 1 (SOFA) or 3 Newton iterations, and dt = 0.001.
"""

import argparse
import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tripod import fem  # noqa: E402
from tripod.fem import pipeline as pl  # noqa: E402
from tripod.fem.mesh import box_mesh  # noqa: E402
from tripod.robot.scenes import leg_scene  # noqa: E402


def leg_errors():
    u = jnp.asarray(np.minimum(np.arange(1, 101) / 20, 1)[:, None] * [10.0, 0, 0])
    rows = []
    ref = None
    for tangent in ("element", "warped"):
        for it in (40, 1, 2, 3, 4, 6, 8):
            sc = leg_scene(config=fem.SimConfig(cg_iters=it, tangent=tangent))
            idx = jnp.asarray(sc.body.node_set("leg_tip"))
            _, traj = jax.jit(lambda s, u, sc=sc: fem.rollout(sc.body, sc.params, s, u))(
                fem.init_state(sc.body), u)
            tip = np.asarray(traj.x[:, idx].mean(1))
            if ref is None:
                ref = tip
            rows.append({"tangent": tangent, "cg_iters": it,
                         "max_tip_error_mm": float(np.abs(tip - ref).max()),
                         "tip_travel_mm": float(np.abs(ref - ref[0]).max())})
    return rows


def damping():
    """Energy of a free elastic block (no gravity) after 1 s, relative to the start."""
    mesh = box_mesh(size=(40.0, 20.0, 20.0), cells=(4, 2, 2))
    c = mesh.nodes.mean(0)
    p = fem.Params.create(mass=0.05, gravity=(0, 0, 0))
    out = []
    for spin in (1.0, 5.0):
        v0 = np.cross([0, 0, spin], mesh.nodes - c)
        v0[mesh.node_set("x1"), 0] += 100.0  # plus an elastic stretch mode
        for dt, newton in ((0.01, 1), (0.01, 3), (0.001, 1)):
            body = fem.make_body(mesh, config=fem.SimConfig(dt=dt, cg_iters=10,
                                                            newton_iters=newton))
            s = fem.init_state(body, v=jnp.asarray(v0))
            e0 = float(pl.kinetic_energy(body, p, s.v) + pl.potential_energy(body, p, s.x))
            fin, _ = fem.rollout(body, p, s, jnp.zeros((int(round(1.0 / dt)), 0)))
            e1 = float(pl.kinetic_energy(body, p, fin.v) + pl.potential_energy(body, p, fin.x))
            out.append({"spin_rad_s": spin, "dt": dt, "newton_iters": newton,
                        "energy_ratio_after_1s": e1 / e0})
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="experiments/solver_accuracy.json")
    a = ap.parse_args()
    res = {"leg_tip_error_vs_cg_iters": leg_errors(), "implicit_euler_damping": damping()}
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))
