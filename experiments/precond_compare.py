"""Shared preconditioners for the step's linear solve, compared per CG iteration (issue #17).

The free robot (``tripod_coarse``, no floor) is driven for ``--steps`` steps by random
0..25 mm cable commands (new every 10 steps) on ``--copies`` copies, so that its elements
are deformed and rotated; at that state each copy's implicit system
``A = (1 + hα) M + h (h + β) T(x)`` (the element tangent, free dofs) is solved for the step's
first right-hand side ``h (f(x) − (h + β) T v + f_ext)`` by plain PCG with each candidate
preconditioner, in float64. Reported per iteration k: the relative residual ‖r_k‖ / ‖b‖ and
the relative error in the A-norm against a 400-iteration solve, median and worst over the
copies, and each candidate's cost (multiply-adds per application per copy).

Candidates:
  dense-rotated  today's: the exact dense inverse P0 of the rest matrix, rotated per node
                 (R P0 Rᵀ, R the nodes' mean element rotations).
  dense          P0 without the node rotations.
  pd-axis        Projective-Dynamics-like: the rest matrix's isotropic node-pair part
                 (L_ij = tr K0_ij / 3, one n × n matrix shared by x, y and z), inverted
                 once: I₃ ⊗ ((1 + hα) M + h (h + β) L)⁻¹, no rotation.
  pd-axis-rotated  the same, rotated per node.
  pd-axis-rotated+coarseK  two-level: the K lowest eigenvectors Z of the rest matrix exactly,
                 pd-axis-rotated on the rest (balanced).
  dense-rotated-one-element  P0 rotated by one incident element's rotation per node (its
                 largest), a gather instead of today's volume-weighted mean.
  block-jacobi-rotated  the rotated inverses of the rest matrix's 3 × 3 node blocks.
  two-levelK     the library's default above the dense limit (``preconditioner=
                 "two_level"``, ``coarse_modes=K``): the K lowest eigenmodes of the rest
                 matrix exactly, block-Jacobi on the rest (balanced), rotated per node.

Cables, contacts and their Woodbury corrections are left out: this is the shared part only.

    python experiments/precond_compare.py --out experiments/precond/compare.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from tripod import fem  # noqa: E402
from tripod.fem import elements as el  # noqa: E402
from tripod.fem.operators import Ops, batched_params, to_internal  # noqa: E402
from tripod.fem.precond import nominal_inverse  # noqa: E402
from tripod.robot.scenes import tripod_scene  # noqa: E402

ITERS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


def pcg(apply_a, precond, b, iters: int):
    """Plain PCG from 0 on (3, N, B) fields; the iterates x_1 … x_iters (iters, 3, N, B)."""

    def dot(u, w):
        return jnp.sum(u * w, axis=(0, 1))

    def body(carry, _):
        x, r, z, p, rz = carry
        ap = apply_a(p)
        pap = dot(p, ap)
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)  # 0 once converged
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = dot(r, z)
        p = z + jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0) * p
        return (x, r, z, p, rz_new), (x, r)

    z = precond(b)
    init = (jnp.zeros_like(b), b, z, z, dot(b, z))
    _, (xs, rs) = jax.lax.scan(body, init, None, length=iters)
    return xs, rs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--out", default="runs/precond_compare.json")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    sc = tripod_scene("tripod_coarse", floor=None, dtype=jnp.float64)
    body, params = sc.body, sc.params
    cfg = body.config
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(0, 25, (a.steps // 10, a.copies, body.n_cables)), 10, 0)
    s0 = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (a.copies,) + v.shape),
                                fem.init_state(body))
    state, _ = jax.jit(lambda s, c: fem.rollout(body, params, s, c, batched=True))(
        s0, jnp.asarray(u))
    pb = batched_params(params, a.copies, jnp.float64)
    x, v = to_internal(state.x), to_internal(state.v)
    ops = Ops(body, pb, x)
    h = cfg.dt
    fext = ops.m[None] * pb["g"][:, None, :]
    b = h * (ops.force_minus_tangent((h + pb["beta"]) * v) + fext) * ops.free

    # the candidates' shared parts (host numpy, as make_body builds P0)
    n = body.n_nodes
    lam, mu = el.lame(float(params.E), float(params.nu))
    k0 = lam * np.asarray(body.k_lam.todense()) + mu * np.asarray(body.k_mu.todense())
    mass = np.asarray(body.mass_w) * float(params.mass)
    free3 = np.asarray(body.free)
    alpha, beta = float(params.alpha), float(params.beta)
    blocks = k0.reshape(3, n, 3, n)
    lap = (blocks[0, :, 0] + blocks[1, :, 1] + blocks[2, :, 2]) / 3.0  # (n, n)
    a_pd = h * (h + beta) * lap + (1 + h * alpha) * np.diag(mass)
    free_node = free3.min(0)
    a_pd = a_pd * free_node[:, None] * free_node[None] + np.diag(1.0 - free_node)
    p_pd = jnp.asarray(np.linalg.inv(a_pd))
    bj = jnp.asarray(nominal_inverse(sp.csr_matrix(k0), mass, free3, h, alpha, beta, False))
    p0 = body.precond
    R = ops.R
    fr = ops.free

    def dense(r):
        return (p0 @ r.reshape(3 * n, -1)).reshape(r.shape) * fr

    def pd(r):
        return jnp.einsum("ij,cjb->cib", p_pd, r) * fr

    def rotated_by(frames, inner):
        return lambda r: el.matvec(frames, inner(el.tmatvec(frames, r * fr))) * fr

    def rotated(inner):
        return rotated_by(R, inner)

    def block_jacobi(r):
        return el.matvec(bj[..., None], r * fr) * fr

    # two-level: the k lowest eigenvectors Z of the rest matrix A0 (eigenvalues Λ) handled
    # exactly, pd-axis on their A0-complement: R [(I − Z Zᵀ) P_pd (I − Z Zᵀ) + Z Λ⁻¹ Zᵀ] Rᵀ
    free_dof = free3.reshape(-1)
    a0 = h * (h + beta) * k0 + (1 + h * alpha) * np.diag(np.tile(mass, 3))
    a0 = a0 * free_dof[:, None] * free_dof[None] + np.diag(1.0 - free_dof)
    lam_a0, vec_a0 = np.linalg.eigh(a0)

    def two_level(kz):
        z = jnp.asarray(vec_a0[:, :kz])
        inv_l = jnp.asarray(1.0 / lam_a0[:kz])

        def apply(r):
            rf = r.reshape(3 * n, -1)
            c = z.T @ rf
            rp = (rf - z @ c).reshape(r.shape)
            q = pd(rp).reshape(3 * n, -1)
            q = q - z @ (z.T @ q)
            return (q + z @ (inv_l[:, None] * c)).reshape(r.shape) * fr
        return apply

    # node frames from one element per node (its largest incident one): a gather, not the
    # volume-weighted scatter of every incident element's rotation
    tets, vol = np.asarray(body.tets), np.asarray(body.vol)
    best = np.full(n, -1)
    for e in np.argsort(vol):  # ascending: the largest incident element is written last
        best[tets[e]] = e
    r_one = ops.Q[:, :, jnp.asarray(best)]

    cands = {"dense-rotated": (ops.precond, 3 * n * 3 * n),
             "dense": (dense, 3 * n * 3 * n),
             "pd-axis": (pd, 3 * n * n),
             "pd-axis-rotated": (rotated(pd), 3 * n * n),
             "block-jacobi-rotated": (rotated(block_jacobi), 9 * n)}
    cands["dense-rotated-one-element"] = (rotated_by(r_one, dense), 3 * n * 3 * n)
    for kz in (6, 30, 100):
        cands[f"pd-axis-rotated+coarse{kz}"] = (rotated(two_level(kz)), 3 * n * n + 4 * kz * 3 * n)
    for kz in (32, 64, 128):  # the library's two-level (the default above the dense limit)
        tl = tripod_scene("tripod_coarse", floor=None, dtype=jnp.float64, config=cfg.replace(
            preconditioner="two_level", coarse_modes=kz)).body
        cands[f"two-level{kz} (block-Jacobi rotated + coarse)"] = (
            Ops(tl, pb, x).precond, 9 * n + 3 * kz * 3 * n)
    apply_a = ops.system
    ref, _ = pcg(apply_a, ops.precond, b, 400)
    ref = ref[-1]

    def a_norm(e):
        return jnp.sqrt(jnp.sum(e * apply_a(e), axis=(0, 1)))

    ref_norm = a_norm(ref)
    b_norm = jnp.sqrt(jnp.sum(b * b, axis=(0, 1)))
    rows = []
    last = max(ITERS)
    for name, (pc, macs) in cands.items():
        xs, rs = jax.jit(lambda bb, pc=pc: pcg(apply_a, pc, bb, last))(b)
        per = {}
        for k in ITERS:
            res = np.asarray(jnp.sqrt(jnp.sum(rs[k - 1] ** 2, axis=(0, 1))) / b_norm)
            err = np.asarray(a_norm(xs[k - 1] - ref) / ref_norm)
            per[k] = dict(residual_median=float(np.median(res)), residual_max=float(res.max()),
                          error_median=float(np.median(err)), error_max=float(err.max()))
        rows.append(dict(preconditioner=name, macs_per_application=int(macs), iterations=per))
        print(f"{name:22s} {macs / 1e6:5.2f} M mult-adds  " + "  ".join(
            f"k={k}: {per[k]['error_max']:.1e}" for k in (2, 4, 6, 8, 16)), flush=True)
    out = dict(mesh="tripod_coarse", scene="free robot", copies=a.copies, steps=a.steps,
               dtype="float64", rhs="the step's first right-hand side",
               reference="400 PCG iterations with dense-rotated",
               reference_residual_max=float(np.max(np.asarray(
                   jnp.sqrt(jnp.sum((b - apply_a(ref)) ** 2, axis=(0, 1))) / b_norm))),
               wall_s=round(time.perf_counter() - t0, 1), results=rows)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
