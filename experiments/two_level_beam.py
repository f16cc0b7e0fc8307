"""Clamped beams above the dense preconditioner's limit: block-Jacobi against the two-level
preconditioner (issue #17).

A slender cantilever (200 × 20 × 20 mm, E = 15997.6 kPa, 0.08 kg, lumped mass, clamped at
x = 0) under gravity, float32, default ``SimConfig`` but for the preconditioner, on two box
meshes above ``dense_max_dofs``. For each preconditioner:

* ``iters_to_1e-4``: CG iterations to a relative residual of 1e-4 on the first step's system
  (rest state, float64 on the host, the library's preconditioner data);
* the default tolerance mode (``cg_tol="auto"``: 1e-4), 0.6 s: the tip sag at the end over
  the Euler–Bernoulli sag (the linear tetrahedron's bending locking puts the settled value
  near 0.88 on 6 × 6 cells through the section), whether it has stopped (last 0.1 s change
  over the sag), the largest step residual, and the wall time of the rollout (compile
  included, one process);
* a fixed count (``cg_tol=None``) of 4 and 16 iterations: the same sag ratio and residual.

::

    python experiments/two_level_beam.py --out experiments/precond/two-level-beam.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from tripod import fem
from tripod.fem import elements as el
from tripod.fem.mesh import box_mesh

LENGTH, H, MASS, E = 200.0, 20.0, 0.08, 15997.6155
MESHES = {"beam-8640": (40, 6, 6), "beam-19200": (50, 8, 8)}
PRECONDS = {"block_jacobi": ("block_jacobi", 64), "two_level32": ("two_level", 32),
            "two_level64": ("two_level", 64), "two_level128": ("two_level", 128)}


def iterations_to(body, params, tol: float, cap: int = 5000) -> int:
    """PCG iterations to ‖r‖ ≤ tol ‖b‖ on the rest-state system with gravity (float64)."""
    n = body.n_nodes
    dt = body.config.dt
    lam, mu = el.lame(float(params.E), float(params.nu))
    k0 = lam * body_sparse(body.k_lam) + mu * body_sparse(body.k_mu)
    m = np.tile(np.asarray(body.mass_w, np.float64) * float(params.mass), 3)
    free = np.asarray(body.free, np.float64).reshape(-1)
    a = (dt * dt * k0 + sp.diags(m)).tocsr()
    blocks = np.asarray(body.precond, np.float64)  # (3, 3, N)
    u = np.asarray(body.precond_coarse, np.float64)
    inv = np.asarray(body.precond_coarse_inv, np.float64)

    def apply_a(p):
        return (a @ (p * free)) * free + p * (1 - free)

    def bj(q):
        return np.einsum("abn,bn->an", blocks, q.reshape(3, n)).reshape(-1)

    def precond(q):
        q = q * free
        if not u.shape[1]:
            return bj(q) * free
        c = u.T @ q
        w = bj(q - u @ c)
        return (w - u @ (u.T @ w) + u @ (c * inv)) * free

    b = np.zeros(3 * n)
    b[2 * n:] = dt * m[2 * n:] * -9810.0
    b *= free
    x, r = np.zeros_like(b), b.copy()
    z = precond(r)
    d, rz, nb = z.copy(), r @ z, np.linalg.norm(b)
    for i in range(cap):
        if np.linalg.norm(r) <= tol * nb:
            return i
        ad = apply_a(d)
        alpha = rz / (d @ ad)
        x, r = x + alpha * d, r - alpha * ad
        z = precond(r)
        rz, rz_old = r @ z, rz
        d = z + (rz / rz_old) * d
    return cap


def body_sparse(m):
    return sp.csr_matrix((np.asarray(m.data, np.float64), np.asarray(m.indices),
                          np.asarray(m.indptr)), shape=m.shape)


def run(mesh, name, cg_tol, cg_iters):
    kind, modes = PRECONDS[name]
    cfg = fem.SimConfig(mass_mode="lumped", preconditioner=kind, coarse_modes=modes,
                        cg_tol=cg_tol, cg_iters=cg_iters)
    t0 = time.perf_counter()
    body = fem.make_body(mesh, fixed="x0", config=cfg, dtype=jnp.float32)
    build = time.perf_counter() - t0
    p = fem.Params.create(mass=MASS, E=E, dtype=jnp.float32)
    t0 = time.perf_counter()
    _, traj = jax.jit(lambda s: fem.rollout(body, p, s, jnp.zeros((60, 0)), save_every=10))(
        fem.init_state(body))
    tip = np.asarray(traj.x)[:, mesh.node_set("x1"), 2].mean(1) - H / 2
    wall = time.perf_counter() - t0
    expected = -(MASS * 9810.0 / LENGTH) * LENGTH**4 / (8 * E * H**4 / 12)
    return body, p, dict(
        sag_ratio=[round(float(t / expected), 4) for t in tip],
        last_change_share=round(float(abs(tip[-1] - tip[-2]) / abs(expected)), 5),
        residual_max=float(jnp.max(traj.diag.residual)), rollout_wall_s=round(wall, 1),
        body_build_s=round(build, 1))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    p.add_argument("--out", default="runs/two-level-beam.json")
    a = p.parse_args(argv)
    rows = []
    for mname in a.meshes:
        mesh = box_mesh(size=(LENGTH, H, H), cells=MESHES[mname])
        for pname in PRECONDS:
            body, params, tol_run = run(mesh, pname, "auto", 4)
            row = dict(mesh=mname, tets=body.n_tets, dofs=3 * body.n_nodes,
                       preconditioner=pname,
                       iters_to_1e_4=iterations_to(body, params, 1e-4), tolerance_mode=tol_run)
            for it in (4, 16):
                row[f"fixed_{it}"] = run(mesh, pname, None, it)[2]
            rows.append(row)
            print(f"{mname} ({row['tets']} tets, {row['dofs']} dofs) {pname:13s} "
                  f"iters to 1e-4: {row['iters_to_1e_4']:4d}; tolerance mode: sag "
                  f"{tol_run['sag_ratio'][-1]:.3f}, last change {tol_run['last_change_share']}"
                  f", {tol_run['rollout_wall_s']} s (build {tol_run['body_build_s']} s); "
                  f"fixed 4: sag {row['fixed_4']['sag_ratio'][-1]:.3f}, residual max "
                  f"{row['fixed_4']['residual_max']:.1e}; fixed 16: sag "
                  f"{row['fixed_16']['sag_ratio'][-1]:.3f}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(dtype="float32", steps=60, dt=0.01, rows=rows),
                                      indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
