"""The linear solve of a step: projected preconditioned CG on the cable saddle-point system
(Gould, Hribar & Nocedal 2001), its cable columns, the actuator force limit and the rigid
momentum balance of an unconverged residual.

Every function takes an :class:`tripod.fem.operators.Ops` (one linearisation point, a batch
of copies) and fields in the internal (3, N, B) layout.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg

from tripod.fem import cables as cab
from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem import fused
from tripod.fem.operators import TINY, Ops, dot
from tripod.fem.xla import materialise


@jax.named_scope("cg")
def pcg(ops: Ops, rhs, x0, split, iters: int, y0, split_last=None):
    """(Projected) preconditioned CG on ``A x = rhs`` from x0 with a fixed iteration count.

    ``split(r) → (r̃, z, y)`` returns the residual to keep, the search-direction residual and
    the multipliers removed from r (plain CG: ``(r, P r, None)``; see :func:`kkt_solve`).
    ``split_last(r) → (r̃, y)``, if given, is the same without z, for the last iteration of
    the fixed count: no search direction follows it, so its preconditioner application (a
    fifth of a 4-iteration solve's, the dense one's ≈ 1.4 M multiply-adds per copy) is
    skipped. Returns ``(x, Σ y, r, n)`` with r the final (reduced) residual and n (B,) the
    iterations each copy used: those that moved it (a copy whose preconditioned residual is
    at round-off stops), and in the tolerance mode only those it needed, the batch running
    on to its slowest copy.
    """
    r, z, y = split(ops.system(x0) - rhs)
    ysum = None if y0 is None else y0 + y
    d = -z
    rz = dot(r, z)
    # Stop (per copy) once the preconditioned residual has dropped by ~1/eps: past that, α is
    # a ratio of two round-off numbers.
    floor = (10.0 * jnp.finfo(rhs.dtype).eps) ** 2 * jnp.maximum(rz, TINY)
    tol = ops.cg_tol
    bound = None if tol is None else tol * tol * ops.res_scale_sq

    def unconverged(r):  # (B,) relative residual above the tolerance (None: fixed count)
        if tol is None:
            return None
        rk = ops.keep(r) * ops.free
        return dot(rk, rk) > bound

    def advance(carry):  # the step along d: (x, the unreduced residual, ok)
        x, r, d, rz = carry[:4]
        ad = ops.system(d)
        dad = dot(d, ad)
        ok = (dad > TINY) & (rz > floor)
        alpha = jnp.where(ok, rz / jnp.where(ok, dad, 1.0), 0.0)
        return x + alpha * d, r + alpha * ad, ok

    def body_fn(i, carry):
        x, r, d, rz, ys, n, open_ = carry  # open_: unconverged(r), once per iteration
        x, r, ok = advance(carry)
        used = ok if tol is None else ok & ((i < iters) | open_)
        r, z, y = split(r)
        if ys is not None:
            ys = ys + y
        rz_new = dot(r, z)
        beta = jnp.where(ok, rz_new / jnp.where(ok, rz, 1.0), 0.0)
        return (x, r, jnp.where(ok, -z + beta * d, d), jnp.where(ok, rz_new, rz), ys,
                n + used.astype(rhs.dtype), unconverged(r))

    init = (x0, r, d, rz, ysum, jnp.zeros_like(rz), unconverged(r))
    if tol is None:
        if split_last is None:
            x, r, _, _, ysum, n, _ = jax.lax.fori_loop(0, iters, body_fn, init)
            return x, ysum, r, n
        carry = jax.lax.fori_loop(0, iters - 1, body_fn, init)
        x, r, ok = advance(carry)
        r, y = split_last(r)
        ysum = None if y is None else carry[4] + y
        return x, ysum, r, carry[5] + ok.astype(rhs.dtype)
    # tolerance mode: at least ``iters``, then until every copy's relative residual is ≤ tol
    # or at round-off (a tolerance below float precision stops there, not at the cap)
    cap = max(iters, ops.cfg.cg_max_iters)

    def cond(c):
        i, (_, _, _, rz, _, _, open_) = c
        return (i < iters) | ((i < cap) & jnp.any(open_ & (rz > floor)))

    _, (x, r, _, _, ysum, n, _) = jax.lax.while_loop(
        cond, lambda c: (c[0] + 1, body_fn(c[0], c[1])), (0, init))
    return x, ysum, r, n


def _plain_split(ops: Ops):
    return lambda r: (r, ops.precond(r), None)


def _no_split(r):  # plain CG's last iteration: nothing to reduce, no direction to make
    return r, None


def plain_solve(ops: Ops, rhs, delta_c, cable_force, iters: int):
    """PCG without cable constraints (no cables, or commanded tensions ``cable_force`` = h Jᵀu
    on the right-hand side); constrained components start at ``delta_c``. → (δ, r)."""
    if cable_force is not None:
        rhs = rhs - cable_force * ops.free
    x0 = jnp.zeros_like(rhs) if delta_c is None else delta_c
    delta, _, r, n = pcg(ops, rhs, x0, _plain_split(ops), iters, None, _no_split)
    return delta, r, n


def _cholesky_inverse(w):
    """L⁻¹ of the lower Cholesky factor of each of ``w`` (B, n, n), any n (XLA; other backends
    and float64)."""
    eye = jnp.broadcast_to(jnp.eye(w.shape[-1], dtype=w.dtype), w.shape)
    return jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(w), eye, lower=True)


@jax.named_scope("cable_columns")
def cable_columns(ops: Ops, grad, active):
    """Preconditioned cable columns P Jᵀ (3, N, C, B) of the active cables, and the projector
    matrix W = J P Jᵀ (B, C, C) (identity rows for inactive cables)."""
    body = ops.body
    n_c = body.n_cables
    eye = jnp.eye(n_c, dtype=grad.dtype)
    # Jᵀ e_i for every active cable in one scatter, then P Jᵀ in one batched call
    if body.dense_precond:
        # Jᵀ e_i lives on the ~30 nodes cable i touches: one (3N × 3·n_b) block of P0 per
        # cable (6.6× fewer products than the columns of all cable-touched nodes)
        n_b = body.cable_block_nodes.shape[1]
        nodes = body.cable_block_nodes.T.reshape(-1)  # (n_b·C,) node of (j, i)
        # Jᵀ e_i on cable i's own node list: (3, n_b, C, B), [:, j, i] at node (j, i)
        cols = cab.jac_transpose_columns(grad, body.cable_block_local, body.cable_w, active,
                                         n_b)
        cols = ops.keep(cols.reshape(3, n_b * n_c, -1), nodes)  # (3, n_b·C, B)
        q = el.tmatvec(ops.R[:, :, nodes], cols).reshape(3, n_b, n_c, -1)
        q = jnp.transpose(q, (2, 0, 1, 3)).reshape(n_c, 3 * n_b, -1)  # (C, 3·n_b, B)
        # copies stay the minor axis of the product (a (C, B, 3N) result was transposed
        # element by element, 50 µs per copy-step)
        z = jnp.einsum("cnk,ckb->cnb", body.precond_cable_blocks, q)  # (C, 3N, B)
        z = jnp.transpose(z.reshape(n_c, 3, body.n_nodes, -1), (1, 2, 0, 3))  # (3, N, C, B)
        pcols = ops.finish_precond(el.matvec(ops.R[:, :, :, None, :], z))
    else:
        cols = cab.jac_transpose_columns(grad, body.cable_nodes, body.cable_w, active,
                                         body.n_nodes)
        pcols = ops.precond(cols)  # (3, N, C, B)
    W = cab.jac_apply_columns(grad, body.cable_nodes, body.cable_w, pcols)  # J_i P Jᵀ_j
    W = W * active[:, None] * active[None, :] + eye[:, :, None] * (1.0 - active)[:, None, :]
    # into memory copies-minor (C, C, B) first: fused into the transpose to LAPACK's
    # batch-leading layout, W's gathers from the columns ran copy by copy (strided reads)
    W = jnp.moveaxis(materialise(W), -1, 0)  # (B, C, C)
    return pcols, W


def kkt_solve(ops: Ops, grad, rhs, c, active, iters: int, delta_c=None):
    """Solve ``A δ = rhs + Jᵀ μ + p, J δ = c`` (active cable rows only), with the components
    constrained by ``ops.keep`` prescribed to ``delta_c`` and ``p`` their reaction impulse,
    by projected PCG.

    Args:
      grad: (3, C, P, B) cable point gradients defining J.
      rhs: (3, N, B); c: (C, B) constraint right-hand sides; active: (C, B) 0/1.
      delta_c: (3, N, B) prescribed values of the constrained components (or None: 0).

    Returns:
      ``(δ (3, N, B), μ (C, B), r (3, N, B), n (B,))``; μ is zero on inactive rows; r is the
      final residual ``A δ − rhs − Jᵀμ``, which on the constrained components is the reaction
      p; n the CG iterations (see :func:`pcg`).
    """
    body = ops.body
    n_c = body.n_cables
    jac = functools.partial(cab.jac_apply, grad, body.cable_nodes, body.cable_w)
    jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                              n_nodes=body.n_nodes, kernel=ops.fused)
    x0 = jnp.zeros_like(rhs) if delta_c is None else delta_c
    if n_c == 0:
        delta, _, r, n = pcg(ops, rhs, x0, _plain_split(ops), iters, None, _no_split)
        return delta, jnp.zeros_like(c), r, n
    pcols, W = cable_columns(ops, grad, active)
    if ops.fused:
        # W (symmetric positive definite) factored once per linearisation and applied in C++.
        # Not LAPACK: its batched kernels split big batches over XLA's intra-op pool and wait
        # for the parts on a pool thread, and two such calls at once on the 2-core CPU's
        # 2-thread pool wait for each other forever (every step program at 4,096 copies hung)
        w_inv = fused.cholesky_inverse(_cholesky_inverse, W)

        def w_solve(y):  # y (C, B)
            return fused.slot_solve(w_inv, y[:, None, :])[:, 0, :]
    else:
        def w_solve(y):  # y (C, B)
            return jnp.linalg.solve(W, y.T[..., None])[..., 0].T

    def combine(coef):  # Σ_j P Jᵀ_j coef_j → (3, N, B)
        # unrolled: XLA CPU turned the multiply-and-reduce over the cable axis into an XNNPACK
        # reduction 25× slower than this fused loop (it was a quarter of the robot's step)
        return sum(pcols[:, :, j] * coef[j] for j in range(n_c))

    def split(r):
        """Residual with its cable-force part removed, the projected preconditioned residual,
        and the multipliers removed: r − Jᵀ y, P r − P Jᵀ y, y = W⁻¹ J P r. Keeping r reduced
        avoids the cancellation of the large Jᵀμ part (residual update, Gould et al. 2001);
        the removed y add up to the multipliers μ."""
        pr = ops.precond(r)
        y = w_solve(jac(pr) * active) * active
        return r - jac_t(y) * ops.free, pr - combine(y), y

    def split_last(r):
        """``split`` without P r: J P r = (P Jᵀ)ᵀ r (P is symmetric), from the columns held."""
        jpr = (fused.column_dot(pcols, r) if ops.fused  # (XLA's sum: 145 µs at 4,096 copies)
               else jnp.sum(pcols * r[:, :, None, :], axis=(0, 1)))
        y = w_solve(jpr * active) * active
        return r - jac_t(y) * ops.free, y

    delta0 = x0 + combine(w_solve((c - (jac(x0) if delta_c is not None else 0.0)) * active))
    delta, mu, r, n = pcg(ops, rhs, delta0, split, iters, jnp.zeros_like(c), split_last)
    # Remove round-off drift off the constraint manifold (exact for the linearised constraint).
    delta = delta + combine(w_solve((c - jac(delta)) * active))
    return delta, mu * active, r, n


def held_cables(tmax, tension, length, target):
    """The actuator force limit decided from the last step (one solve per step): a cable whose
    last tension reached the limit, pulling (pushing) while still longer (shorter) than its
    target, is held at ±limit this step instead of its length. A cable first exceeding the
    limit does so for one step (its reported tension then shows it) and is held from the
    next. Returns ``(held (C, B) 0/1, held tensions (C, B))``."""
    pull = (tension >= tmax) & (length > target)
    push = (tension <= -tmax) & (length < target)
    held = (pull | push).astype(tension.dtype)
    return held, jnp.where(pull, tmax, -tmax) * held


def _limit_tensions(ops: Ops, dmu, active):
    """Cables whose first-solve tension −μ/h exceeds the actuator limit: (saturated (C, B),
    their tensions held at the limit (C, B))."""
    h, tmax = ops.h, ops.cfg.max_cable_tension
    t1 = -dmu / h
    saturated = (jnp.abs(t1) > tmax).astype(t1.dtype) * active
    return saturated, jnp.clip(t1, -tmax, tmax) * saturated


def resolve_limited(ops: Ops, grad, rhs, c, active, dmu, delta_c):
    """Re-solve with the saturated cables force-controlled at the limit → (δ, μ, r, n); μ
    reports the limited tensions as −μ/h. ``rhs`` is masked to the free dofs."""
    body, h = ops.body, ops.h
    saturated, t_fixed = _limit_tensions(ops, dmu, active)
    jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                              n_nodes=body.n_nodes, kernel=ops.fused)
    rhs2 = (rhs - h * jac_t(t_fixed)) * ops.free
    delta, dmu2, r, n = kkt_solve(ops, grad, rhs2, c, active * (1.0 - saturated),
                                   ops.cfg.cg_iters, delta_c)
    return delta, dmu2 - h * t_fixed, r, n


def force_limit_pass(ops: Ops, grad, rhs, c, active, first, delta_c):
    """The actuator force limit without a contact re-solve: the re-solve runs only when a cable
    of some copy exceeds the limit (``lax.cond`` on the whole batch; in walking none does, and
    the step stays one linear solve). Inside an outer ``vmap`` of :func:`step_batch` the
    condition becomes a select and both branches run (same results). ``first`` and the
    result are ``(δ, μ, r, n)``, n the iterations of both solves."""
    delta, dmu, r, n = first
    saturated, _ = _limit_tensions(ops, dmu, active)

    def resolve():
        *out, n2 = resolve_limited(ops, grad, rhs, c, active, dmu, delta_c)
        return (*out, n + n2)

    return jax.lax.cond(jnp.any(saturated > 0), resolve, lambda: (delta, dmu, r, n))


#: Floor load (a fraction of the copy's weight) below which :func:`rigid_balance` fades in on
#: the smooth contact: 1 % (196 mN for the 2 kg robot, one node 0.2 mm deep in the penalty);
#: standing and walking with a foot down carry far more, and keep the correction off.
BALANCE_FADE = 0.01


@jax.named_scope("rigid_balance")
def rigid_balance(ops: Ops, delta, r):
    """Remove the net force and torque of the unconverged CG residual ``r`` (3, N, B) on the
    free dofs by a rigid velocity correction of ``delta``: ``δ += keep(Δv + Δω × d)`` with
    ``M Δv = −Σ r`` and ``I Δω = −Σ d × r`` (d = x − centre of mass). A fixed iteration count
    leaves a residual whose net force and torque are spurious external impulses: under violent
    cable commands 4 iterations made a free-falling robot rise instead of fall. Rigid motions
    change neither cable lengths nor (to first order) elastic forces, so the correction keeps
    the cable constraint and restores momentum balance (exactly for translation). Applied to
    bodies without fixed nodes, and only to copies off the floor (on the floor the contact
    impulses close the balance): with the constraint contacts, copies with no active contact;
    with the smooth contact, faded by ``(1 − L / L₀)³`` for a floor load ``L = Σ fₙ`` below
    ``L₀`` = :data:`BALANCE_FADE` × the copy's weight (0 above it), which is C² in the contact
    forces, so the step stays smooth as the last foot leaves or the first one lands (an
    on/off gate there made the distance walked jump: 0.041 mm in 200 steps of a gait whose
    hop left one node in contact, ``experiments/walk_jump.py``). Returns the corrected δ."""
    m = ops.m  # (N, B)
    rk = ops.keep(r)
    x = ops.x
    mt = jnp.sum(m, 0)  # (B,)
    com = jnp.sum(x * m[None], 1) / mt
    d = x - com[:, None, :]
    force = jnp.sum(rk, 1)  # (3, B)
    torque = jnp.sum(jnp.cross(d, rk, axis=0), 1)
    inertia = el.second_moment(d, m)  # (3, 3, B)
    dv = -force / mt
    # closed form, not LAPACK's batched LU: see ``kkt_solve``'s W
    dw = -el.matvec(el.inverse3(inertia), torque)
    corr = dv[:, None, :] + jnp.cross(dw[:, None, :], d, axis=0)
    cs = ops.contact
    if isinstance(cs, con.SmoothContact):  # faded out as the floor takes the weight
        load = jnp.sum(con.ndot(cs.normal, cs.force0), 0)  # (B,) Σ fₙ ≥ 0
        full = BALANCE_FADE * mt * jnp.linalg.norm(ops.pb["g"], axis=0) + TINY
        corr = corr * (jnp.clip(1.0 - load / full, 0.0, 1.0) ** 3)[None, None, :]
    elif cs is not None:  # copies touching the floor: the contacts take the balance
        corr = corr * (jnp.sum(cs.act, 0) == 0)[None, None, :]
    return delta + corr
