"""Time stepping: ``init_state``, ``step``, ``step_batch``, ``rollout`` (pure, jittable).

Implicit step (SOFA's ``EulerImplicitSolver``, Rayleigh damping α, β):

    ((1 + hα) M + h (h + β) T) Δv = h [f(x_t) + f_ext − α M v_t − (h + β) T v_t] + Jᵀ μ
    J Δv = (L_target − L(x_t)) / h − J v_t
    v_{t+1} = v_t + Δv,   x_{t+1} = x_t + h v_{t+1}

with T = −∂f/∂x the tangent stiffness (see ``SimConfig.tangent``), J = ∂L/∂x the cable-length
Jacobian and μ the cable impulses (tension = −μ/h). This is ONE linear solve per step, as SOFA.
Unlike SOFA, the matrix also holds the cables' geometric stiffness ``h² Σ_c T_c ∂²L_c/∂x²``
(previous tension, clamped at 0): a cable at tension T stiffens its eyelet points laterally by
~T/ℓ, and treating that explicitly is unstable on fine meshes (light nodes, k h²/m ≫ 4: the fine
leg diverged with all three cables pulled 4 mm before this term was added).
``newton_iters > 1`` adds Newton corrections of nonlinear backward Euler: forces, rotations and
cable Jacobians are re-evaluated at ``x_t + h v_k`` and the residual
``M(v_k − v_t) − h[f + f_ext − αMv_k − βTv_k] − Jᵀμ`` is driven to zero.

The saddle-point system is solved by *projected* preconditioned CG (Gould, Hribar & Nocedal
2001): every iterate satisfies the linearised cable constraints exactly (to round-off), whatever
the iteration count, and CG only reduces the elastic residual. Iteration counts are fixed, so the
step jits and vmaps; gradients flow through the iterations (they are the exact derivatives of
what is computed, which is what finite differences check).

Cable modes: ``two_sided`` (SOFA's default displacement constraint, the cable can push),
``pull_only`` (a tendon: cables whose solved tension comes out negative are released and the
system re-solved, a two-pass active set), ``force`` (the command is the tension).

Explicit option: symplectic Euler with ``substeps`` sub-steps; cables then are projected
position constraints (one Gauss–Newton projection per sub-step, mass-weighted).

Layout: internally every field is (3, N, B) with the copy axis last (see ``elements``); the
public functions take and return per-copy ``(N, 3)`` states or batched ``(B, N, 3)`` ones.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem import cables as cab
from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem import solver
from tripod.fem.body import Body
from tripod.fem.operators import (
    TINY,
    Ops,
    batched_params,
    dot,
    from_internal,
    to_internal,
)
from tripod.fem.precond import roaming_copies, roaming_need, roaming_shares
from tripod.fem.types import Diagnostics, Params, State
from tripod.fem.xla import materialise, materialise_contact


class SimulationError(RuntimeError):
    """A rollout produced non-finite values or inverted elements."""


def _step_core(body: Body, pb, x, v, tension, u, contact_force):
    """One step for a batch in internal layout: x, v, contact_force (3, N, B); tension, u (C, B).

    Returns ``(x, v, tension, contact_force, residual (B,), cable_error (B,), cg_iterations
    (B,))`` of the next step.
    """
    cfg = body.config
    if cfg.integrator == "explicit":
        return _explicit_step(body, pb, x, v, u, contact_force)
    x, v, contact_force, cs = _contact_terms(body, pb, x, v, contact_force)
    return _implicit_core(body, pb, x, v, tension, u, contact_force, cs)


def _slot_tiers(body: Body, cs, batch: int, solve):
    """``solve(b)`` with the contact-slot tier of this step, ``b`` the body with its settings.

    No roaming slots when no copy touches off the static slot set (their D = 0 would
    correct nothing), else roaming slots for a subset of the copies (:class:`tripod.fem.
    precond.RoamingSubset`): the smallest share whose subset holds every copy touching off
    the set, else for all. The preconditioner is the same in every case, at different costs.
    The ``lax.cond`` wraps the solve alone: around the whole step XLA CPU compiled the
    branches' element gathers and layouts worse (a cond of two identical branches around
    the step cost 4–7 % at 256 copies, around the solve 2 %)."""
    shares = roaming_shares(body, batch) if cs is not None else ()
    if not shares:
        return solve(body)
    touching = jnp.sum(roaming_need(body, cs) > 0)
    branch = functools.partial(solve, body.replace(contact_roaming_share=1.0))
    for share in reversed(shares):
        subset = roaming_copies(body.replace(contact_roaming_share=share), batch)
        branch = functools.partial(jax.lax.cond, touching <= subset, functools.partial(
            solve, body.replace(contact_roaming_share=share)), branch)
    return jax.lax.cond(touching == 0,
                        functools.partial(solve, body.replace(contact_roaming_slots=0)), branch)


def _implicit_core(body: Body, pb, x, v, tension, u, contact_force, cs):
    """The implicit step after the floor's terms (``cs``; see :func:`_step_core`)."""
    cfg = body.config
    h, mode, n_c = cfg.dt, cfg.cable_mode, body.n_cables
    smooth = cs is not None and cfg.floor.smooth
    it = dict(v_k=v, mu=jnp.zeros_like(u) if n_c else jnp.zeros((0, x.shape[-1]), x.dtype),
              p=jnp.zeros_like(x),
              target=body.cable_rest[:, None] - u if mode != "force" else None, held=None,
              cg=jnp.zeros(x.shape[-1:], x.dtype))
    for k in range(cfg.newton_iters):
        it, cs, ops, r, active = _newton_solve(body, pb, k, x, v, tension, u, cs, it)
    v_k = it["v_k"]
    new_tension = u if mode == "force" else -it["mu"] / h
    if smooth:
        # v_k into memory first: XLA CPU fused the whole velocity update (the cable
        # combination's 9 columns, the momentum correction) into the contact force's output
        # transpose (234 µs per copy-step at 1,024 copies, against 5 µs)
        v_k = materialise(v_k)
        contact_force = cs.force(v_k - v, h)
    elif cs is not None:
        contact_force = con.new_forces(cs, it["p"], v_k, pb["friction"], h)
    # diagnostics only: no derivative (√ at a zero residual would send NaN into gradients)
    rk = jax.lax.stop_gradient(ops.keep(r) * ops.free)
    residual = jnp.sqrt(dot(rk, rk) / ops.res_scale_sq)
    x_new = x + h * v_k
    return (x_new, v_k, new_tension, contact_force, residual,
            _cable_error(body, x_new, it["target"], active, new_tension), it["cg"])


def _contact_terms(body: Body, pb, x, v, contact_force):
    """The floor's terms at the start of a step (None without a floor): the smooth model's
    linearised penalty and friction, or the projected model's predicted active set. The state
    and the terms are computed once into memory (see :func:`tripod.fem.xla.materialise`),
    with or without a floor: fused into the element gathers, the (B, N, 3) → (3, N, B)
    transpose became strided reads in each of them (the free robot at 1,024 copies: 624 →
    558 µs per copy-step). → ``(x, v, contact_force, cs)``."""
    cfg = body.config
    if cfg.floor is None:
        return (*materialise((x, v)), contact_force, None)
    x, v, contact_force = materialise((x, v, contact_force))
    if cfg.floor.smooth:
        cs = con.smooth_terms(cfg.floor, body.contact_mask, x, v, pb["friction"], pb["mass"],
                              cfg.dt)
    else:
        cs = con.candidates(cfg.floor, body.contact_mask, x, v, contact_force, pb["friction"],
                            cfg.dt)
    return x, v, contact_force, materialise_contact(cs)


def _newton_solve(body: Body, pb, k: int, x, v, tension, u, cs, it):
    """Linearised solve number ``k`` of the step (k = 0: the linearly implicit step; k > 0:
    Newton corrections of backward Euler at ``x + h v_k``).

    ``it`` carries the iterate: ``v_k`` (3, N, B), the accumulated cable impulses ``mu`` (C, B),
    contact reactions ``p`` (3, N, B) and the cable ``target`` lengths (clipped to the cable
    speed limit at k = 0), and ``cg`` (B,) the CG iterations so far. Returns ``(it, cs, ops,
    r, active)``: the contact terms (refined by a second pass of the projected model), the last
    operators, the final residual and the cable rows solved for (None in force mode or without
    cables)."""
    cfg, h = body.config, body.config.dt
    mode, n_c = cfg.cable_mode, body.n_cables
    smooth = cs is not None and cfg.floor.smooth
    v_k, mu_acc, p_acc, target, held = (it["v_k"], it["mu"], it["p"], it["target"],
                                        it["held"])
    x_lin = x if k == 0 else x + h * v_k
    # Cable geometric stiffness T ∂²L/∂x², with the latest non-negative tension estimate.
    t_est = jnp.maximum(tension if k == 0 else -mu_acc / h, 0.0) if n_c else None
    ops = Ops(body, pb, x_lin, t_est, cs, slots=False)  # the slots: per tier, around the solve
    m = ops.m[None]
    fext = m * pb["g"][:, None, :]
    length, grad = cab.lengths_and_tangents(x_lin, body.cable_nodes, body.cable_w,
                                            body.cable_seg)
    jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                              n_nodes=body.n_nodes, kernel=ops.fused)
    if k == 0 and target is not None and cfg.max_cable_speed is not None:
        reach = cfg.max_cable_speed * h
        target = jnp.clip(target, length - reach, length + reach)
    if k == 0:  # f(x_t) − (h + β) T v_t + f_ext − α M v_t
        rhs = h * (ops.force_minus_tangent((h + pb["beta"]) * v) + fext - pb["alpha"] * m * v)
    else:
        res = m * (v_k - v) - h * (ops.force_minus_tangent(pb["beta"] * v_k) + fext
                                   - pb["alpha"] * m * v_k)
        rhs = -res + (jac_t(mu_acc) if n_c else 0.0) + p_acc
    # prescribed contact velocity changes (first solve only; later ones keep them)
    delta_c = (cs.delta0 * body.free[:, :, None]
               if (cs is not None and not smooth and k == 0) else None)
    rhs0 = rhs
    if smooth:  # the linearised contact force at the current iterate (D Δv in the matrix)
        rhs = rhs + h * cs.force0 - (cs.apply(v_k - v) if k else 0.0)
    elif cs is not None:
        rhs = rhs + h * cs.friction  # kinetic friction on sliding nodes
    rhs = rhs * ops.free
    b_sq = dot(ops.keep(rhs), ops.keep(rhs))
    weight = h * fext * ops.free
    ops.res_scale_sq = jax.lax.stop_gradient(b_sq + dot(weight, weight) + TINY)
    # commanded tensions u pull: force = −T ∂L/∂x (force mode)
    cable_force = h * jac_t(u) if (mode == "force" and n_c) else None
    lagged_limit = bool(smooth and cfg.max_cable_tension is not None and n_c
                        and mode != "force")
    contact_pass = cs is not None and not smooth and k == 0 and cfg.floor.passes == 2
    clamp_pass = (cfg.max_cable_tension is not None and k == 0 and n_c and mode != "force"
                  and not lagged_limit)
    c = None if (mode == "force" or n_c == 0) else (
        (target - length) / h - (cab.jac_apply(grad, body.cable_nodes, body.cable_w, v)
                                 if k == 0 else 0.0))

    def solve(b):
        """The step's solve with the slot correction of body ``b`` → (δ, Δμ, r, n, active,
        held), and the refined contact terms and operators of the projected model's second
        pass (no such pass where ``_slot_tiers`` branches: roaming tiers are the smooth
        contact's)."""
        o = ops.with_slots(b)
        if c is None:
            delta, r, n = solver.plain_solve(o, rhs, delta_c, cable_force, cfg.cg_iters)
            dmu, active, hd = jnp.zeros_like(mu_acc), None, held
        else:
            delta, dmu, r, n, active, hd = _cable_solve(o, k, grad, rhs, c, delta_c, length,
                                                        target, tension, v_k, mu_acc,
                                                        lagged_limit, held)
        if contact_pass:
            cs2, o, delta, dmu, r, n = _second_pass(body, pb, o, cs, grad, rhs0, c, active,
                                                    bool(clamp_pass), (delta, dmu, r, n), x,
                                                    v, cable_force)
            return (delta, dmu, r, n, active, hd), (cs2, o)
        if clamp_pass:
            delta, dmu, r, n = solver.force_limit_pass(o, grad, rhs, c, active,
                                                       (delta, dmu, r, n), delta_c)
        return (delta, dmu, r, n, active, hd), None

    if contact_pass:  # the projected model: one tier (no roaming subsets)
        (delta, dmu, r, n, active, held), (cs, ops) = solve(body)
    else:
        (delta, dmu, r, n, active, held), _ = _slot_tiers(body, cs, x.shape[-1], solve)
    if cfg.rigid_balance and not body.has_fixed:
        delta = solver.rigid_balance(ops, delta, r)
    it = dict(v_k=(v_k + delta) * body.free[:, :, None], mu=mu_acc + dmu,
              p=p_acc + cs.constrained(r) if (cs is not None and not smooth) else p_acc,
              target=target, held=held, cg=it["cg"] + jax.lax.stop_gradient(n))
    return it, cs, ops, r, active


def _cable_solve(ops: Ops, k: int, grad, rhs, c, delta_c, length, target, tension, v_k,
                 mu_acc, lagged_limit: bool, held):
    """The cable-constrained solve of displacement-controlled cables (``two_sided``, or
    ``pull_only``'s two-pass active set on the sign of the tension). With ``lagged_limit``
    (the smooth contact's one-solve step) cables at the actuator's force limit in the last
    step are held at it, decided at k = 0 (``held`` (C, B) 0/1 is kept for later Newton
    corrections). → ``(δ, Δμ, r, CG iterations (B,), active rows (C, B), held)``."""
    body, cfg, h = ops.body, ops.cfg, ops.h
    free_rows = jnp.ones_like(c)
    t_fixed = None
    if lagged_limit:
        if k == 0:
            held, t_fixed = solver.held_cables(cfg.max_cable_tension, tension, length, target)
            rhs = rhs - h * cab.jac_transpose_apply(grad, body.cable_nodes, body.cable_w,
                                                    t_fixed, n_nodes=body.n_nodes,
                                                    kernel=ops.fused) * ops.free
        free_rows = 1.0 - held
    if cfg.cable_mode == "two_sided":
        active = free_rows
        delta, dmu, r, n = solver.kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
    else:  # pull_only: two-pass active set on the sign of the tension
        pred = length + h * cab.jac_apply(grad, body.cable_nodes, body.cable_w, v_k)
        active = ((pred > target) | (tension > 0)).astype(c.dtype) * free_rows
        _, dmu, _, n1 = solver.kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
        active = active * ((-(mu_acc + dmu)) > 0).astype(c.dtype)
        delta, dmu, r, n = solver.kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
        n = n1 + n
    if t_fixed is not None:
        dmu = dmu - h * t_fixed  # held cables report their limited tension
    return delta, dmu, r, n, active, held


def _explicit_step(body: Body, pb, x, v, u, contact_force):
    """The explicit integrator's step in :func:`_step_core`'s return layout (no residual: there
    is no linear solve)."""
    cfg = body.config
    x_new, v_new, ten = _explicit_core(body, pb, x, v, u)
    held = (None if cfg.cable_mode == "force" else
            jnp.ones_like(u) if cfg.cable_mode == "two_sided" else (ten > 0).astype(u.dtype))
    target = body.cable_rest[:, None] - u
    zero = jnp.zeros((x.shape[-1],), x.dtype)
    return (x_new, v_new, ten, contact_force, zero,
            _cable_error(body, x_new, target, held, ten), zero)


def _cable_error(body: Body, x, target, held, tension):
    """Largest |L(x) − target| (mm) per copy (B,) over the cables in ``held`` (C, B) 0/1 (None:
    none, force mode), less those at the actuator's force limit."""
    batch = x.shape[-1]
    if held is None or not body.n_cables:
        return jnp.zeros((batch,), x.dtype)
    x, target, held, tension = jax.lax.stop_gradient((x, target, held, tension))
    length, _ = cab.lengths_and_tangents(x, body.cable_nodes, body.cable_w, body.cable_seg)
    if body.config.max_cable_tension is not None:
        held = held * (jnp.abs(tension) < body.config.max_cable_tension * (1 - 1e-6))
    return jnp.max(jnp.abs(length - target) * held, axis=0)


def _second_pass(body: Body, pb, ops: Ops, cs, grad, rhs0, c, active, clamp: bool, first,
                 x, v, cable_force):
    """Second solve of the projected / lagged contact models: add unpredicted floor hits,
    release adhesive contacts, clip the friction patches to their cones, and (``clamp``) hold
    cables of the first solve's ``active`` set beyond the actuator's force limit at it.
    ``first`` is the first solve's ``(δ, μ, r, n)``. Returns ``(cs, ops, δ, μ, r, n)``, n the
    CG iterations of both solves."""
    cfg, h = body.config, body.config.dt
    delta, dmu, r, n1 = first
    cs = materialise_contact(con.refine(
        cfg.floor, cs, body.contact_mask, x, v, v + delta, cs.constrained(r), h,
        pb["friction"], body.contact_patch))
    ops = ops.with_contact(cs)
    delta_c = cs.delta0 * body.free[:, :, None]
    rhs2 = (rhs0 + h * cs.friction) * ops.free
    if c is None:  # force mode or no cables
        delta, r, n = solver.plain_solve(ops, rhs2, delta_c, cable_force, cfg.cg_iters)
        return cs, ops, delta, dmu, r, n1 + n
    if clamp:
        delta, dmu, r, n = solver.resolve_limited(ops, grad, rhs2, c, active, dmu, delta_c)
    else:
        delta, dmu, r, n = solver.kkt_solve(ops, grad, rhs2, c, active, cfg.cg_iters,
                                            delta_c)
    return cs, ops, delta, dmu, r, n1 + n


def _explicit_core(body: Body, pb, x, v, u):
    cfg = body.config
    if cfg.floor is not None:
        raise NotImplementedError("floor contact needs the implicit integrator")
    hs = cfg.dt / cfg.substeps
    free = body.free[:, :, None]
    m = (body.mass_w[:, None] * pb["mass"][None, :])[None]
    inv_m = free / m
    n_c = body.n_cables
    target = body.cable_rest[:, None] - u

    def sub(_, carry):
        x, v, ten = carry
        ops = Ops(body, pb, x)
        f = ops.elastic_force() + m * pb["g"][:, None, :] - pb["alpha"] * m * v
        if n_c and cfg.cable_mode == "force":
            _, grad = cab.lengths_and_tangents(x, body.cable_nodes, body.cable_w, body.cable_seg)
            f = f - cab.jac_transpose_apply(grad, body.cable_nodes, body.cable_w, u,
                                            n_nodes=body.n_nodes)
        v = (v + hs * inv_m * f) * free
        xn = x + hs * v
        if n_c and cfg.cable_mode != "force":
            length, grad = cab.lengths_and_tangents(xn, body.cable_nodes, body.cable_w,
                                                    body.cable_seg)
            jt = cab.jac_transpose_columns(grad, body.cable_nodes, body.cable_w,
                                           jnp.ones_like(u), body.n_nodes)  # (3, N, C, B)
            mjt = jt * inv_m[:, :, None]
            W = cab.jac_apply_columns(grad, body.cable_nodes, body.cable_w, mjt)
            viol = length - target
            act = jnp.ones_like(viol) if cfg.cable_mode == "two_sided" else (viol > 0).astype(
                viol.dtype)
            eye = jnp.eye(n_c, dtype=x.dtype)[:, :, None]
            W = W * act[:, None] * act[None, :] + eye * (1 - act)[:, None, :]
            lam = jnp.linalg.solve(jnp.moveaxis(W, -1, 0), (viol * act).T[..., None])[..., 0].T
            dx = -jnp.sum(mjt * lam[None, None], axis=2)
            xn = xn + dx
            v = v + dx / hs
            ten = lam / hs**2  # force M Δx / h² = −Jᵀ λ / h²  ⇒  tension λ / h²
        return xn, v, ten

    ten0 = jnp.zeros_like(u)
    x, v, ten = jax.lax.fori_loop(0, cfg.substeps, sub, (x, v, ten0))
    return x, v, (u if cfg.cable_mode == "force" else ten)


# ----------------------------------------------------------------------------- public API


def init_state(body: Body, x=None, v=None) -> State:
    """A state at rest (or at given positions/velocities (N, 3), mm and mm/s)."""
    x = body.rest_x if x is None else jnp.asarray(x, body.rest_x.dtype)
    v = jnp.zeros_like(x) if v is None else jnp.asarray(v, x.dtype)
    for name, a in (("x", x), ("v", v)):
        if a.shape != body.rest_x.shape:
            raise ValueError(f"{name} must have shape {body.rest_x.shape}, got {a.shape}")
    zero = jnp.zeros((), x.dtype)
    return State(x=x, v=v, t=zero, tension=jnp.zeros((body.n_cables,), x.dtype),
                 contact=jnp.zeros_like(x), diag=Diagnostics.zeros(zero))


def _is_concrete(a) -> bool:
    return not isinstance(a, jax.core.Tracer)


def check_controls(body: Body, u, batch: int | None):
    """Shape check always; finiteness check whenever the values are concrete."""
    u = jnp.asarray(u, body.rest_x.dtype)
    want = (body.n_cables,) if batch is None else (batch, body.n_cables)
    if u.shape != want:
        raise ValueError(f"cable command must have shape {want} "
                         f"(cables {list(body.cable_names)}), got {u.shape}")
    if _is_concrete(u) and not bool(np.all(np.isfinite(np.asarray(u)))):
        raise ValueError(f"cable command contains NaN or inf: {np.asarray(u)}")
    return u


def step_batch(body: Body, params: Params, state: State, u) -> State:
    """Advance a batch of copies one step.

    Args:
      body: the shared :class:`Body`.
      params: :class:`Params` with scalar (shared) or (B,)-leading (per-copy) leaves.
      state: :class:`State` with a leading batch axis: x, v, contact (B, N, 3), t (B,),
        tension (B, C).
      u: (B, C) cable commands: shortenings (mm) or tensions (kg·mm/s², force mode).

    Returns:
      The next :class:`State` (same layout).
    """
    batch = state.x.shape[0]
    u = check_controls(body, u, batch)
    pb = batched_params(params, batch, body.rest_x.dtype)
    x, v, ten, fc, res, err, n_cg = _step_core(body, pb, to_internal(state.x),
                                         to_internal(state.v), state.tension.T, u.T,
                                         to_internal(state.contact))
    return State(x=from_internal(x), v=from_internal(v), t=state.t + body.config.dt,
                 tension=ten.T, contact=from_internal(fc),
                 diag=Diagnostics(residual=res, cable_error=err, cg_iterations=n_cg,
                                  friction_excess=friction_excess(body, pb, fc)))


def friction_excess(body: Body, pb, fc):
    """``Diagnostics.friction_excess`` (B,) of the contact forces fc (3, N, B) (kg·mm/s²)
    with per-copy parameters ``pb``: 0 without a floor. Not differentiated (the norms'
    derivative at zero force would be undefined)."""
    floor = body.config.floor
    if floor is None:
        return jnp.zeros(fc.shape[-1], fc.dtype)
    fc = jax.lax.stop_gradient(fc)
    n = floor.normal
    fn = con.ndot(n, fc)  # (N, B)
    t = fc - con.nvec(n, fn)
    ft = jnp.sqrt(con.ndot(t, t))
    over = jnp.maximum(ft - pb["friction"][None, :] * jnp.maximum(fn, 0.0), 0.0)
    # the components as explicit sums and both node sums in one reduction: written as
    # reductions over the component axis and then the nodes, XLA CPU (jaxlib 0.10.2) made
    # one YNNPACK fusion of it that took 16 µs per copy at 1,024 copies and 120–160 µs at
    # 4,096 (≈ 0.4 µs this way; experiments/README.md)
    s = jnp.sum(jnp.stack([over, ft]), axis=1)  # (2, B)
    return s[0] / jnp.maximum(s[1], TINY)


def step(body: Body, params: Params, state: State, u) -> State:
    """Advance one copy one step: state.x, state.v (N, 3); u (C,). Pure; jit/vmap/grad it."""
    u = check_controls(body, u, None)
    batched = jax.tree_util.tree_map(lambda a: a[None], state)
    out = step_batch(body, params, batched, u[None])
    return jax.tree_util.tree_map(lambda a: a[0], out)


def rollout(body: Body, params: Params, state: State, controls, *, batched: bool = False,
            remat: bool = True, save_every: int = 1):
    """Run ``len(controls)`` steps with ``lax.scan``.

    Args:
      controls: (T, C) cable commands, or (T, B, C) with ``batched=True``.
      remat: rematerialise each step in the backward pass (``jax.checkpoint``), so memory for
        ``jax.grad`` grows with T by one state per step, not by the solver's internals.
      save_every: keep every k-th state in the trajectory (k must divide T).

    Returns:
      ``(final_state, trajectory)`` where trajectory is a :class:`State` with a leading time
      axis (T // save_every, ...).
    """
    controls = jnp.asarray(controls, body.rest_x.dtype)
    if controls.ndim != (3 if batched else 2):
        raise ValueError(f"controls must be (T, {'B, ' if batched else ''}C), got "
                         f"{controls.shape}")
    check_controls(body, controls[0], state.x.shape[0] if batched else None)
    if _is_concrete(controls) and not bool(np.all(np.isfinite(np.asarray(controls)))):
        bad = int(np.argmax(~np.all(np.isfinite(np.asarray(controls)).reshape(
            len(controls), -1), axis=1)))
        raise ValueError(f"controls contain NaN or inf (first at step {bad})")
    if len(controls) % save_every:
        raise ValueError(f"save_every={save_every} must divide the number of steps "
                         f"{len(controls)}")
    if state.diag is None:  # a state built by hand: the scan carries the step's diagnostics
        zero = jnp.zeros(state.t.shape, state.x.dtype)
        state = state.replace(diag=Diagnostics.zeros(zero))
    fn = step_batch if batched else step
    one = jax.checkpoint(fn) if remat else fn

    def inner(s, u):
        s = one(body, params, s, u)
        return s, None

    def outer(s, us):
        s, _ = jax.lax.scan(inner, s, us)
        return s, s

    chunks = controls.reshape((len(controls) // save_every, save_every) + controls.shape[1:])
    return jax.lax.scan(outer, state, chunks)


def elastic_forces(body: Body, params: Params, x) -> jnp.ndarray:
    """Internal elastic forces (kg·mm/s²) at positions x: (N, 3) → (N, 3), (B, N, 3) → same."""
    xb = x if x.ndim == 3 else x[None]
    pb = batched_params(params, xb.shape[0], body.rest_x.dtype)
    f = from_internal(Ops(body, pb, to_internal(xb)).elastic_force())
    return f if x.ndim == 3 else f[0]


def kinetic_energy(body: Body, params: Params, v) -> jnp.ndarray:
    """½ vᵀ M v (kg·mm²/s²) of one copy, v (N, 3)."""
    return 0.5 * params.mass * jnp.sum(body.mass_w[:, None] * v * v)


def potential_energy(body: Body, params: Params, x) -> jnp.ndarray:
    """Elastic (corotational: ½ uᵀ K0 u in each element's rotated frame; neo-Hookean: Ψ) plus
    gravitational energy (kg·mm²/s²) of one copy, x (N, 3)."""
    xi = to_internal(x[None])
    pb = batched_params(params, 1, body.rest_x.dtype)
    ops = Ops(body, pb, xi)
    if body.config.material == "corotational":
        fe = el.corotational_stress_product(ops.F, ops.Q, pb["lam"], pb["mu"], body.vol,
                                            body.grad_n, subtract_identity=True)
        # ½ Σ_e (Qᵀx − X)·K0(Qᵀx − X) = ½ Σ_e Σ_i (x_i − Q X_i)·g_i with g the elastic gradient
        xe = el.gather_elements(xi, body.tets)
        xr = el.matvec(ops.Q[:, :, None], el.gather_elements(
            to_internal(body.rest_x[None]), body.tets))
        elastic = 0.5 * jnp.sum((xe - xr) * fe)
    else:
        elastic = ops._nh_energy(xi)
    grav = -params.mass * jnp.sum(body.mass_w[:, None] * x * params.gravity)
    return elastic + grav


def check_finite(traj: State) -> None:
    """Raise :class:`SimulationError` naming the first step with non-finite positions."""
    x = np.asarray(traj.x)
    ok = np.isfinite(x).reshape(len(x), -1).all(axis=1)
    if not ok.all():
        raise SimulationError(f"simulation diverged: non-finite positions from saved step "
                              f"{int(np.argmin(ok))}")


def min_volume_ratio(body: Body, x) -> jnp.ndarray:
    """Smallest det F over elements (per copy for (B, N, 3) input; < 0 means inverted)."""
    xb = x if x.ndim == 3 else x[None]
    xi = to_internal(xb)
    F = el.grad_field(el.gather_elements(xi, body.tets), body.grad_n)
    r = el.det3(F).min(axis=0)
    return r if x.ndim == 3 else r[0]


def batching_step(body: Body):
    """``step(params, state, u)`` for one copy whose ``vmap`` runs :func:`step_batch`.

    Environments are written for one robot and batched with ``jax.vmap``; a plain ``vmap`` of
    :func:`step` adds the batch axis in front of the kernel's copy-minor layout (measured 2.5×
    slower on this CPU). This wrapper's custom batching rule hands the whole batch to the
    batched kernel instead (unbatched leaves are broadcast; parameters may be shared or
    per-copy). Nested ``vmap`` (e.g. env copies inside a ``vmap`` over sweep configurations)
    merges the axes, so the kernel sees all K·B copies as one batch. Forward only (no custom
    derivative rule): differentiate :func:`step` or :func:`rollout` directly.
    """

    def _full(axis_size, tree, batched):
        return jax.tree_util.tree_map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)),
            tree, batched)

    @jax.custom_batching.custom_vmap
    def many(params, state, u):
        # state and u carry a leading copy axis (B,); every params leaf too
        return step_batch(body, params, state, u)

    @many.def_vmap
    def _many_rule(axis_size, in_batched, params, state, u):
        # an outer vmap of K over B copies: run the K·B copies as one batch
        params, state, u = _full(axis_size, (params, state, u), tuple(in_batched))
        k, b = u.shape[:2]

        def flat(a):
            return a.reshape((k * b,) + a.shape[2:])

        out = many(*jax.tree_util.tree_map(flat, (params, state, u)))
        out = jax.tree_util.tree_map(lambda a: a.reshape((k, b) + a.shape[1:]), out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_batching.custom_vmap
    def one(params, state, u):
        return step(body, params, state, u)

    @one.def_vmap
    def _rule(axis_size, in_batched, params, state, u):
        # every parameter leaf gets the copy axis too (step_batch broadcasts shared ones the
        # same way), so an outer vmap can merge its axis with this one in ``many``'s rule
        out = many(*_full(axis_size, (params, state, u), tuple(in_batched)))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one
