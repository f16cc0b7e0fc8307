"""The robot on a mesh above the dense preconditioner's limit, on the projected floor, with
and without contact slots on the two-level preconditioner (issue #17).

The robot meshed at 12 mm (``python -m tripod.mesh --kind tripod --size 12``: 4,082 nodes,
15,573 tetrahedra, 12,246 dofs; generated into ``--mesh-dir`` if absent), one copy, float32,
default ``SimConfig`` (so the two-level preconditioner and the tolerance mode, 1e-4), the
projected contact: ``--steps`` zero-command steps dropped from rest, then ``--steps`` steps of
the committed 0° gait. Per variant: the wall of each part (the first includes compiling), the
largest step residual (above 1e-4: some solve hit ``cg_max_iters``), and the distance the
platform moved in the gait part::

    python experiments/two_level_robot.py --out experiments/precond/two-level-robot.json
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
from tripod.cli import mesh as mesh_cli
from tripod.fem.mesh import load_mesh
from tripod.robot.gait import gait_commands, model_gait_dir, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene

VARIANTS = {"two-level, slots (default)": None, "two-level, no slots": 0}


def run(mesh, slots, steps: int) -> dict:
    t0 = time.perf_counter()
    sc = tripod_scene(mesh, config=robot_config("projected"), floor=study_floor(),
                      dtype=jnp.float32, settle_steps=0, contact_slots=slots)
    body = sc.body
    build = time.perf_counter() - t0
    u = jnp.asarray(gait_commands(body.cable_names, steps, tuned_gait(0.0, model_gait_dir(
        "projected"))), jnp.float32)
    roll = jax.jit(lambda s, c: fem.rollout(body, sc.params, s, c))
    plat = np.asarray(body.node_set("platform"))
    out = dict(dense=body.dense_precond, coarse_modes=int(body.precond_coarse.shape[1]),
               contact_slots=body.contact_slots, body_build_s=round(build, 1))
    s = fem.init_state(body)
    for part, cmd in (("drop", jnp.zeros_like(u)), ("gait", u)):
        t0 = time.perf_counter()
        s_new, traj = roll(s, cmd)
        jax.block_until_ready(s_new)
        out[part] = dict(wall_s=round(time.perf_counter() - t0, 1),
                         residual_max=float(traj.diag.residual.max()),
                         residual_median=float(jnp.median(traj.diag.residual)),
                         platform_moved_mm=round(float(np.linalg.norm(
                             np.asarray(s_new.x)[plat, :2].mean(0)
                             - np.asarray(s.x)[plat, :2].mean(0))), 3),
                         finite=bool(np.isfinite(np.asarray(s_new.x)).all()))
        s = s_new
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--mesh-dir", default="runs/meshes")
    p.add_argument("--out", default="runs/two-level-robot.json")
    a = p.parse_args(argv)
    path = Path(a.mesh_dir) / "tripod_h12.msh"
    if not path.exists():
        mesh_cli.main(["--kind", "tripod", "--size", "12", "--name", "tripod_h12", "--out",
                       a.mesh_dir])
    mesh = load_mesh(path)
    rows = {}
    for name, slots in VARIANTS.items():
        rows[name] = r = run(mesh, slots, a.steps)
        print(f"{name:28s} slots {r['contact_slots']:3d}: drop {r['drop']['wall_s']} s "
              f"(residual max {r['drop']['residual_max']:.1e}), gait {r['gait']['wall_s']} s "
              f"(residual max {r['gait']['residual_max']:.1e}, moved "
              f"{r['gait']['platform_moved_mm']} mm)", flush=True)
    out = dict(mesh="tripod_h12", nodes=mesh.n_nodes, tets=int(len(mesh.tets)), steps=a.steps,
               dtype="float32", friction_model="projected", variants=rows)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
