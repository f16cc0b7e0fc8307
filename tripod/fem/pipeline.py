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

import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem import cables as cab
from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem.body import Body
from tripod.fem.types import Diagnostics, Params, State

_TINY = 1e-30
#: From this many copies on, the element kernels run on lists of (E, B) planes.
_PLANES_MIN_BATCH = 16


class SimulationError(RuntimeError):
    """A rollout produced non-finite values or inverted elements."""


@jax.custom_jvp
def _materialise(tree):
    """``tree`` (of float arrays) unchanged, but computed once into memory.

    XLA CPU fuses cheap elementwise producers into each of their consumers and recomputes them
    there, and drops optimisation barriers before fusion (jaxlib 0.10.2). The contact sets are
    derived from the (B, N, 3) state through strided transposing reads; they were recomputed
    inside every 9-column cable fusion and the output transposes (at 1,024 copies 1,477 →
    1,045 µs per copy-step with this). A while loop whose trip count XLA cannot know (1, from
    the data; 0 for a NaN, which leaves the values as they are) is a fusion boundary; its
    body adds zero. Derivative: the identity."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    first = leaves[0].reshape(-1)[0]
    trips = (first == first).astype(jnp.int32)

    def body(carry):  # k · 0.0 in floating point is not folded away (an integer k · 0 is)
        k, vals = carry
        return k + 1, [v + k.astype(v.dtype) * 0.0 for v in vals]

    _, out = jax.lax.while_loop(lambda c: c[0] < trips, body, (jnp.int32(0), leaves))
    return jax.tree_util.tree_unflatten(treedef, out)


@_materialise.defjvp
def _materialise_jvp(primals, tangents):
    return _materialise(primals[0]), tangents[0]


def _materialise_contact(cs):
    """A :class:`tripod.fem.contact.ContactSet` with all its arrays (every field but the
    static ``normal``) computed once (see :func:`_materialise`)."""
    names = [f.name for f in dataclasses.fields(cs) if f.name != "normal"]
    vals = _materialise(tuple(getattr(cs, k) for k in names))
    return dataclasses.replace(cs, **dict(zip(names, vals, strict=True)))


# ----------------------------------------------------------------------------- batch context


def _batched_params(params: Params, batch: int, dtype):
    """Per-copy parameter vectors: scalars are shared; leaves with a leading (B,) axis are not."""

    def leaf(v, trailing):
        v = jnp.asarray(v, dtype)
        if v.ndim == trailing:
            return jnp.broadcast_to(v[..., None], v.shape + (batch,))
        if v.ndim == trailing + 1 and v.shape[0] == batch:
            return jnp.moveaxis(v, 0, -1)
        raise ValueError(f"parameter leaf of shape {v.shape} fits neither a shared value nor a "
                         f"batch of {batch}")

    E, nu = leaf(params.E, 0), leaf(params.nu, 0)
    lam, mu = el.lame(E, nu)
    return dict(lam=lam, mu=mu, mass=leaf(params.mass, 0), alpha=leaf(params.alpha, 0),
                beta=leaf(params.beta, 0), g=leaf(params.gravity, 1),
                friction=leaf(params.friction, 0))


class _Ops:
    """Operators of one linearisation point, for a batch (all fields (3, N, B))."""

    def __init__(self, body: Body, pb, x, cable_tension=None, contact=None):
        cfg = body.config
        self.contact = contact  # con.ContactSet or None
        self.cable_tension = cable_tension  # (C, B) ≥ 0, for the cables' geometric stiffness
        # segment geometry for that stiffness depends on x only: once per linearisation
        self.cable_segments = (None if cable_tension is None else cab.segment_frames(
            x, body.cable_nodes, body.cable_w, body.cable_seg))
        self.body, self.pb, self.cfg = body, pb, cfg
        self.cg_tol = (None if cfg.cg_tol is None or (cfg.cg_tol == "auto" and body.dense_precond)
                       else 1e-4 if cfg.cg_tol == "auto" else float(cfg.cg_tol))
        self.res_scale_sq = None  # (B,) the residual's scale² (tolerance mode; see _step_core)
        self.n = body.n_nodes
        self.h = cfg.dt
        self.m = body.mass_w[:, None] * pb["mass"][None, :]  # (N, B)
        self.free = body.free[:, :, None]  # (3, N, 1)
        xe = el.gather_elements(x, body.tets)
        F = el.grad_field(xe, body.grad_n)
        self.x = x
        self.Q = el.rotations(F, xe, body.rest_frame, cfg.rotation)
        self.F = F
        self.R = _node_rotations(body, self.Q)
        # sliced once per linearisation, not per CG iteration (for a few copies the stacked
        # arrays are faster: 1 copy of the leg ran 35 % slower on planes)
        big = x.shape[-1] >= _PLANES_MIN_BATCH
        self.Qp = el.planes(self.Q) if big else self.Q
        self.Rp = el.planes(self.R) if big else self.R
        self.grad = el.grad_planes if big else el.grad_field
        self.slots = None
        if contact is not None and body.contact_slots and body.dense_precond:
            self.slots = _SlotCorrection(body, contact, self.R)

    def with_contact(self, contact):
        """The same linearisation with another contact active set (rotations and forces are
        not recomputed)."""
        new = copy.copy(self)
        new.contact = contact
        new.slots = (_SlotCorrection(self.body, contact, self.R) if self.slots is not None
                     else None)
        return new

    # forces -------------------------------------------------------------------------------
    def elastic_force(self):
        b, pb = self.body, self.pb
        if self.cfg.material == "corotational":
            fe = el.corotational_stress_product(self.F, self.Q, pb["lam"], pb["mu"], b.vol,
                                                b.grad_n, subtract_identity=True)
            return -el.scatter_nodes(fe, b.tets, self.n)
        return -jax.grad(self._nh_energy)(self.x)

    @jax.named_scope("forces")
    def force_minus_tangent(self, w):
        """f(x) − T w (3, N, B). For the corotational element with its own tangent this is one
        kernel call, ``−Q K0 (Qᵀ(x + w) − X)``, instead of a force and a stiffness product."""
        if self.cfg.material == "corotational" and self.cfg.tangent == "element":
            b, pb = self.body, self.pb
            Fw = self.grad(el.gather_elements(self.x + w, b.tets), b.grad_n)
            fe = el.corotational_stress_product(Fw, self.Qp, pb["lam"], pb["mu"], b.vol,
                                                b.grad_n, subtract_identity=True)
            return -el.scatter_nodes(fe, b.tets, self.n)
        return self.elastic_force() - self.tangent(w)

    def _nh_energy(self, x):
        b = self.body
        F = el.grad_field(el.gather_elements(x, b.tets), b.grad_n)
        return jnp.sum(el.neo_hookean_density(F, self.pb["lam"], self.pb["mu"])
                       * b.vol[:, None])

    # stiffness ----------------------------------------------------------------------------
    def tangent(self, p):
        """T p with T = −∂f/∂x (positive semi-definite), p (3, N, B)."""
        b, pb, cfg = self.body, self.pb, self.cfg
        if cfg.tangent == "warped":
            q = el.tmatvec(self.Rp, p).reshape(3 * self.n, -1)
            kq = pb["lam"] * _sparse_matmul(b.k_lam, q) + pb["mu"] * _sparse_matmul(b.k_mu, q)
            return el.matvec(self.Rp, kq.reshape(3, self.n, -1))
        if cfg.material == "corotational":
            G = self.grad(el.gather_elements(p, b.tets), b.grad_n)
            fe = el.corotational_stress_product(G, self.Qp, pb["lam"], pb["mu"], b.vol, b.grad_n,
                                                subtract_identity=False)
            return el.scatter_nodes(fe, b.tets, self.n)
        return jax.jvp(jax.grad(self._nh_energy), (self.x,), (p,))[1]

    def system(self, p):
        """A p = (1 + hα) M p + h (h + β) T p (+ the cables' geometric stiffness and the
        smooth contact's D) on free dofs, identity on fixed ones."""
        h, pb = self.h, self.pb
        pf = p * self.free
        ap = (1.0 + h * pb["alpha"]) * self.m * pf + h * (h + pb["beta"]) * self.tangent(pf)
        if self.cable_tension is not None:
            b = self.body
            ap = ap + h * h * cab.hessian_apply(self.cable_segments, b.cable_nodes, b.cable_w,
                                                self.cable_tension, pf, self.n)
        if isinstance(self.contact, con.SmoothContact):
            ap = ap + self.contact.apply(pf)
        return ap * self.free + p * (1.0 - self.free)

    def keep(self, p, nodes=None):
        """Zero the constrained components (fixed dofs, contact constraints) of a node field
        p (3, N, B) or (3, N, M, B), optionally restricted to node indices ``nodes``."""
        free = self.body.free if nodes is None else self.body.free[:, nodes]
        free = free[:, :, None] if p.ndim == 3 else free[:, :, None, None]
        if self.contact is not None:
            p = self.contact.keep(p, nodes)
        return p * free

    def precond(self, r):
        """Approximate A⁻¹ r on the unconstrained subspace for r (3, N, B), or (3, N, M, B)
        for M columns per copy: the shared nominal inverse rotated by node rotations, with
        the constrained components filtered out before and after (``S P S``)."""
        b = self.body
        R = self.Rp if r.ndim == 3 else self.R[:, :, :, None, :]
        q = el.tmatvec(R, self.keep(r))
        if b.dense_precond:
            z = (b.precond @ q.reshape(3 * self.n, -1)).reshape(q.shape)
        else:
            pc = b.precond[..., None] if r.ndim == 3 else b.precond[..., None, None]
            z = el.matvec(pc, q)
        return self.finish_precond(el.matvec(R, z))

    def finish_precond(self, a):
        """From ``a = P r'`` (r' already filtered) to the preconditioned vector: the Woodbury
        correction for contacts on the slot nodes, then the filter."""
        if self.slots is not None:
            a = a - self.slots.correction(a, self.Rp if a.ndim == 3 else self.R)
        return self.keep(a)


def _sparse_matmul(k, q):
    """``k @ q`` for a shared sparse (BCSR) matrix k (n, n) and q (n, m), with m padded to a
    multiple of 8: XLA CPU's BCSR product took 4–5× longer for 1, 2, 4 or 12 columns than for
    8 or 16 (tripod rest stiffness, 3n = 1,188: ~390 µs for 1 column, ~90 µs for 16)."""
    m = q.shape[-1]
    pad = -m % 8
    if not pad:
        return k @ q
    return (k @ jnp.pad(q, ((0, 0), (0, pad))))[:, :m]


class _SlotCorrection:
    """Exact preconditioner for up to F contacts per copy (Woodbury / Schur complement).

    With ``P ≈ A⁻¹`` and C the constrained components of F contacting nodes (a per-node
    projector Π: all three components for sticking nodes, the normal for sliding ones),
    ``P − P Cᵀ (C P Cᵀ)⁻¹ C P`` on the unconstrained space is exactly the inverse of the
    constrained system when P is (Schur complement identity). The F slots are chosen per copy
    each step among the active contacts on the static candidate nodes ``body.slot_nodes``.
    ``W = T P0_ss Tᵀ + (I − Π)`` with ``T_k = Π_k R_k`` (P0 blocks gathered at the slot nodes)
    is factored once per linearisation (Cholesky, W = L Lᵀ, L⁻¹ kept); each application
    costs two (3F × 3F) triangular products per copy and one product with the candidates'
    columns of the shared P0 (3N × 3S: the robot's feet make that 8× cheaper than all of P0).
    Layout: batch last, 3×3 block products unrolled; W batch-first.

    The same identity serves smooth contact (:class:`tripod.fem.contact.SmoothContact`), a
    PSD stiffness ``Cᵀ D C`` added to the matrix instead of a constraint: with ``G = √D``,
    ``(A + Cᵀ G G C)⁻¹ = P − P Cᵀ G (G C P Cᵀ G + I)⁻¹ G C P``, i.e. Π replaced by G and
    ``I − Π`` by I (a node with D = 0 in a slot changes nothing).
    """

    @jax.named_scope("slot_factor")
    def __init__(self, body: Body, cs, R):
        f = body.contact_slots
        dt = R.dtype
        nodes = body.slot_nodes  # (S,) the static candidates
        batch = R.shape[-1]
        # every candidate its own slot (F = S): a static layout, no per-copy selection
        self.static = f == nodes.shape[0]
        if self.static:
            loc = jnp.broadcast_to(jnp.arange(f)[:, None], (f, batch))
        else:  # slots: the active candidates first (stable order), the rest padding (Π = 0)
            loc = jnp.argsort(-cs.act[nodes], axis=0, stable=True)[:f]  # (F, B) into the set
        idx = nodes[loc]  # (F, B) node ids
        self.loc, self.idx, self.body_nodes = loc, idx, nodes
        if isinstance(cs, con.SmoothContact):
            self.proj = cs.root_at(idx)  # G = √D (3, 3, F, B)
            rest = jnp.broadcast_to(jnp.eye(3, dtype=dt)[:, :, None, None], self.proj.shape)
        else:
            n = cs.normal
            act = jnp.take_along_axis(cs.act, idx, 0)
            stick = jnp.take_along_axis(cs.stick, idx, 0)
            proj = [[stick * (1.0 if a == b else 0.0) + (act - stick) * (n[a] * n[b])
                     for b in range(3)] for a in range(3)]
            self.proj = jnp.stack([jnp.stack(r) for r in proj])  # (3, 3, F, B)
            rest = jnp.eye(3, dtype=dt)[:, :, None, None] - self.proj
        rs = R[:, :, nodes] if self.static else jnp.take_along_axis(R, idx[None, None], 2)
        self.rs = rs
        t = el.mm(self.proj, rs)  # T = Π R  (3, 3, F, B)
        self.p0s = body.precond_slot_cols  # (3N, 3S)
        # W = T P0_ss Tᵀ + (I − Π), built batch-first (B, 3, F, 3, F) from (B, F, F) planes:
        # P0 blocks at the slot pairs are gathered as contiguous 3×3 blocks
        if self.static:
            g = body.precond_slot_blocks  # (F, F, 3, 3), shared
        else:
            loc_t = loc.T  # (B, F)
            g = body.precond_slot_blocks[loc_t[:, :, None], loc_t[:, None, :]]  # (B, F, F, 3, 3)
        tk = [[t[a, c].T[:, :, None] for c in range(3)] for a in range(3)]  # (B, F, 1)
        tl = [[t[a, c].T[:, None, :] for c in range(3)] for a in range(3)]  # (B, 1, F)
        left = [[sum(tk[a][c] * g[..., c, d] for c in range(3)) for d in range(3)]
                for a in range(3)]  # (T P0)[a, d]: (B, F, F)
        eye_f = jnp.eye(f, dtype=dt)
        diag = jnp.transpose(rest, (3, 0, 1, 2))  # (B, 3, 3, F)
        w = jnp.stack([jnp.stack([sum(left[a][d] * tl[e][d] for d in range(3))
                                  + eye_f * diag[:, a, e, :, None] for e in range(3)], axis=2)
                       for a in range(3)], axis=1)  # (B, 3, F, 3, F)
        w = w.reshape(-1, 3 * f, 3 * f)
        # W = L Lᵀ; keep L⁻¹ (batch-leading (B, 3F, 3F)) and apply W⁻¹ = L⁻ᵀ L⁻¹ as two
        # batched mat-vecs (see ``correction``): one triangular inverse per linearisation
        # instead of the two triangular solves of a full inverse
        self.l_inv = _lower_inverse(jnp.linalg.cholesky(w))

    @jax.named_scope("slot_correction")
    def correction(self, a, R):
        """``P Cᵀ (C P Cᵀ)⁻¹ C a`` for a = P r' (3, N, B) or (3, N, M, B)."""
        if a.ndim == 4:
            return jax.vmap(lambda col: self.correction(col, R), in_axes=2, out_axes=2)(a)
        f = self.idx.shape[0]
        at = a[:, self.body_nodes] if self.static else jnp.take_along_axis(a, self.idx[None], 1)
        ca = el.matvec(self.proj, at)  # (3, F, B)
        # A batched matmul, not a broadcast multiply-and-sum: under vmap (the 4-D case) XLA CPU
        # in jaxlib 0.10.2 miscompiles that sum for batches of a few hundred copies and more
        # (jax-ml/jax#39103; copies stopped being independent at B >= 400; tested in
        # tests/test_contact.py). It was also 3x faster.
        y = jnp.einsum("bkl,lb->kb", self.l_inv, ca.reshape(3 * f, -1))
        y = jnp.einsum("blk,lb->kb", self.l_inv, y).reshape(ca.shape)  # W⁻¹ C a
        q = el.tmatvec(self.rs, el.matvec(self.proj, y))  # Rᵀ Π y at the slot nodes
        bidx = jnp.arange(a.shape[-1])[None, :]
        s = self.p0s.shape[1] // 3
        if self.static:
            field = q
        else:
            field = jnp.zeros((3, s, a.shape[-1]), a.dtype).at[:, self.loc, bidx].add(q)
        # only the candidates' columns of P0: (3N × 3S), not (3N)²
        z = (self.p0s @ field.reshape(3 * s, -1)).reshape(a.shape)
        return el.matvec(R, z)


def _diagonal_blocks(m, s: int):
    """The diagonal (s × s) blocks of batch-leading matrices (B, n, n) → (B, n/s, s, s)."""
    q = m.shape[-1] // s
    i = jnp.arange(q)
    return jnp.moveaxis(m.reshape(m.shape[0], q, s, q, s)[:, i, :, i, :], 0, 1)


def _lower_inverse(low):
    """Inverses of batch-leading lower-triangular matrices (B, n, n), n a multiple of 3.

    Bottom-up over block sizes 3, 6, 12, …: the 3 × 3 diagonal blocks are inverted in closed
    form, then pairs of neighbouring diagonal blocks are merged with
    ``[[A, 0], [C, D]]⁻¹ = [[A⁻¹, 0], [−D⁻¹ C A⁻¹, D⁻¹]]``, all blocks of a level in one
    batched product. Sizes other than 3·2ᵏ are padded with an identity block. This replaces
    LAPACK's ``trsm`` against an identity, which took ~190 µs per copy-step and
    factorisation inside the robot's step on XLA CPU (jaxlib 0.10.2; 30–40 µs alone)."""
    b, n = low.shape[0], low.shape[-1]
    if n % 3:
        raise ValueError(f"matrix size {n} is not a multiple of 3")
    size = 3
    while size < n:
        size *= 2
    if size > n:
        pad = jnp.broadcast_to(jnp.eye(size - n, dtype=low.dtype), (b, size - n, size - n))
        low = jnp.concatenate([jnp.pad(low, ((0, 0), (0, 0), (0, size - n))),
                               jnp.pad(pad, ((0, 0), (0, 0), (n, 0)))], axis=1)
    d = _diagonal_blocks(low, 3)  # (B, q, 3, 3): [[a, 0, 0], [b, c, 0], [d, e, f]]
    ia, ic, i_f = 1.0 / d[..., 0, 0], 1.0 / d[..., 1, 1], 1.0 / d[..., 2, 2]
    z = jnp.zeros_like(ia)
    x = jnp.stack([jnp.stack([ia, z, z], -1),
                   jnp.stack([-d[..., 1, 0] * ia * ic, ic, z], -1),
                   jnp.stack([(d[..., 1, 0] * d[..., 2, 1] - d[..., 1, 1] * d[..., 2, 0])
                              * ia * ic * i_f, -d[..., 2, 1] * ic * i_f, i_f], -1)], -2)
    s = 3
    while s < size:
        q2 = size // (2 * s)
        i = jnp.arange(q2)
        c = jnp.moveaxis(low.reshape(b, q2, 2, s, q2, 2, s)[:, i, 1, :, i, 0, :], 0, 1)
        xa, xd = x[:, 0::2], x[:, 1::2]  # (B, q2, s, s) inverses of the A and D blocks
        top = jnp.concatenate([xa, jnp.zeros_like(xa)], -1)
        x = jnp.concatenate([top, jnp.concatenate([-(xd @ (c @ xa)), xd], -1)], -2)
        s *= 2
    return x[:, 0, :n, :n]


@jax.named_scope("node_frames")
def _node_rotations(body: Body, Q):
    """Per-node frames (3, 3, N, B) for the preconditioner: the volume-weighted mean of the
    adjacent element rotations. Not re-orthonormalised: ``R P0 Rᵀ`` stays symmetric positive
    definite for any non-singular R, and for smooth motion the mean is within O(strain) of a
    rotation, so the extra polar iterations bought no CG iterations."""
    w = body.vol / 4.0
    flat = (Q * w[:, None]).reshape(9, Q.shape[2], Q.shape[3])  # (9, E, B)
    s = el.segment_sum_planes(jnp.tile(flat, (1, 4, 1)), body.tets.T.reshape(-1),
                              body.n_nodes)
    return s.reshape(3, 3, body.n_nodes, Q.shape[-1]) * body.node_vol_inv[:, None]


@jax.named_scope("rigid_balance")
def _rigid_balance(ops: _Ops, delta, r):
    """Remove the net force and torque of the unconverged CG residual ``r`` (3, N, B) on the
    free dofs by a rigid velocity correction of ``delta``: ``δ += keep(Δv + Δω × d)`` with
    ``M Δv = −Σ r`` and ``I Δω = −Σ d × r`` (d = x − centre of mass). A fixed iteration count
    leaves a residual whose net force and torque are spurious external impulses: under violent
    cable commands 4 iterations made a free-falling robot rise instead of fall. Rigid motions
    change neither cable lengths nor (to first order) elastic forces, so the correction keeps
    the cable constraint and restores momentum balance (exactly for translation). Applied to
    bodies without fixed nodes, and only to copies with no active floor contact (on the floor
    the contact impulses close the balance). Returns the corrected δ."""
    m = ops.m  # (N, B)
    rk = ops.keep(r)
    x = ops.x
    mt = jnp.sum(m, 0)  # (B,)
    com = jnp.sum(x * m[None], 1) / mt
    d = x - com[:, None, :]
    force = jnp.sum(rk, 1)  # (3, B)
    torque = jnp.sum(jnp.cross(d, rk, axis=0), 1)
    dd = jnp.sum(d * d, 0)  # (N, B)
    inertia = (jnp.sum(m * dd, 0)[None, None] * jnp.eye(3, dtype=x.dtype)[:, :, None]
               - jnp.einsum("anb,cnb->acb", d * m[None], d))
    dv = -force / mt
    dw = -jnp.linalg.solve(jnp.moveaxis(inertia, -1, 0), torque.T[..., None])[..., 0].T
    corr = dv[:, None, :] + jnp.cross(dw[:, None, :], d, axis=0)
    if ops.contact is not None:  # copies touching the floor: the contacts take the balance
        corr = corr * (jnp.sum(ops.contact.act, 0) == 0)[None, None, :]
    return delta + corr


def _dot(a, b):
    """Per-copy inner products of (…, B) fields → (B,)."""
    return jnp.sum(a * b, axis=tuple(range(a.ndim - 1)))


# ----------------------------------------------------------------------------- KKT solve


@jax.named_scope("cable_columns")
def _cable_columns(ops: _Ops, grad, active):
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
    W = jnp.moveaxis(W, -1, 0)  # (B, C, C)
    return pcols, W


def _kkt_solve(ops: _Ops, grad, rhs, c, active, iters: int, delta_c=None):
    """Solve ``A δ = rhs + Jᵀ μ + p, J δ = c`` (active cable rows only), with the components
    constrained by ``ops.keep`` prescribed to ``delta_c`` and ``p`` their reaction impulse,
    by projected PCG.

    Args:
      grad: (3, C, P, B) cable point gradients defining J.
      rhs: (3, N, B); c: (C, B) constraint right-hand sides; active: (C, B) 0/1.
      delta_c: (3, N, B) prescribed values of the constrained components (or None: 0).

    Returns:
      ``(δ (3, N, B), μ (C, B), r (3, N, B))``; μ is zero on inactive rows; r is the final
      residual ``A δ − rhs − Jᵀμ``, which on the constrained components is the reaction p.
    """
    body = ops.body
    n_c = body.n_cables
    jac = functools.partial(cab.jac_apply, grad, body.cable_nodes, body.cable_w)
    jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                              n_nodes=body.n_nodes)
    x0 = jnp.zeros_like(rhs) if delta_c is None else delta_c
    if n_c == 0:
        delta, _, r = _pcg(ops, rhs, x0, _plain_split(ops), iters, None)
        return delta, jnp.zeros_like(c), r
    pcols, W = _cable_columns(ops, grad, active)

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

    delta0 = x0 + combine(w_solve((c - (jac(x0) if delta_c is not None else 0.0)) * active))
    delta, mu, r = _pcg(ops, rhs, delta0, split, iters, jnp.zeros_like(c))
    # Remove round-off drift off the constraint manifold (exact for the linearised constraint).
    delta = delta + combine(w_solve((c - jac(delta)) * active))
    return delta, mu * active, r


def _plain_solve(ops: _Ops, rhs, delta_c, cable_force, iters: int):
    """PCG without cable constraints (no cables, or commanded tensions ``cable_force`` = h Jᵀu
    on the right-hand side); constrained components start at ``delta_c``. → (δ, r)."""
    if cable_force is not None:
        rhs = rhs - cable_force * ops.free
    x0 = jnp.zeros_like(rhs) if delta_c is None else delta_c
    delta, _, r = _pcg(ops, rhs, x0, _plain_split(ops), iters, None)
    return delta, r


def _plain_split(ops: _Ops):
    return lambda r: (r, ops.precond(r), None)


@jax.named_scope("cg")
def _pcg(ops: _Ops, rhs, x0, split, iters: int, y0):
    """(Projected) preconditioned CG on ``A x = rhs`` from x0 with a fixed iteration count.

    ``split(r) → (r̃, z, y)`` returns the residual to keep, the search-direction residual and
    the multipliers removed from r (plain CG: ``(r, P r, None)``; see :func:`_kkt_solve`).
    Returns ``(x, Σ y, r)`` with r the final (reduced) residual.
    """
    r, z, y = split(ops.system(x0) - rhs)
    ysum = None if y0 is None else y0 + y
    d = -z
    rz = _dot(r, z)
    # Stop (per copy) once the preconditioned residual has dropped by ~1/eps: past that, α is
    # a ratio of two round-off numbers.
    floor = (10.0 * jnp.finfo(rhs.dtype).eps) ** 2 * jnp.maximum(rz, _TINY)

    def body_fn(_, carry):
        x, r, d, rz, ys = carry
        ad = ops.system(d)
        dad = _dot(d, ad)
        ok = (dad > _TINY) & (rz > floor)
        alpha = jnp.where(ok, rz / jnp.where(ok, dad, 1.0), 0.0)
        x = x + alpha * d
        r, z, y = split(r + alpha * ad)
        if ys is not None:
            ys = ys + y
        rz_new = _dot(r, z)
        beta = jnp.where(ok, rz_new / jnp.where(ok, rz, 1.0), 0.0)
        return x, r, jnp.where(ok, -z + beta * d, d), jnp.where(ok, rz_new, rz), ys

    tol = ops.cg_tol
    if tol is None:
        x, r, _, _, ysum = jax.lax.fori_loop(0, iters, body_fn, (x0, r, d, rz, ysum))
        return x, ysum, r
    # tolerance mode: at least ``iters``, then until every copy's relative residual is ≤ tol
    bound = tol * tol * ops.res_scale_sq
    cap = max(iters, ops.cfg.cg_max_iters)

    def unconverged(r):
        rk = ops.keep(r) * ops.free
        return jnp.any(_dot(rk, rk) > bound)

    def cond(c):
        i, carry = c
        return (i < iters) | ((i < cap) & unconverged(carry[1]))

    _, (x, r, _, _, ysum) = jax.lax.while_loop(
        cond, lambda c: (c[0] + 1, body_fn(c[0], c[1])), (0, (x0, r, d, rz, ysum)))
    return x, ysum, r


# ----------------------------------------------------------------------------- steps


def _step_core(body: Body, pb, x, v, tension, u, contact_force):
    """One step for a batch in internal layout: x, v, contact_force (3, N, B); tension, u (C, B).

    Returns ``(x, v, tension, contact_force)`` of the next step.
    """
    cfg = body.config
    if cfg.integrator == "explicit":
        x_new, v_new, ten = _explicit_core(body, pb, x, v, u)
        held = (None if cfg.cable_mode == "force" else
                jnp.ones_like(u) if cfg.cable_mode == "two_sided" else (ten > 0).astype(u.dtype))
        target = body.cable_rest[:, None] - u
        return (x_new, v_new, ten, contact_force, jnp.zeros((x.shape[-1],), x.dtype),
                _cable_error(body, x_new, target, held, ten))
    h = cfg.dt
    mode = cfg.cable_mode
    n_c = body.n_cables
    target = body.cable_rest[:, None] - u if mode != "force" else None
    cs = None
    smooth = cfg.floor is not None and cfg.floor.smooth
    if cfg.floor is not None:
        # the (transposed) state and the contact sets computed once into memory, not again
        # inside every consumer (see ``_materialise``); without a floor there are no such
        # consumers, and the free leg's round-off then changed with the batch size
        x, v, contact_force = _materialise((x, v, contact_force))
        if smooth:
            cs = con.smooth_terms(cfg.floor, body.contact_mask, x, v, pb["friction"],
                                  pb["mass"], h)
        else:
            cs = con.candidates(cfg.floor, body.contact_mask, x, v, contact_force,
                                pb["friction"], h)
        cs = _materialise_contact(cs)
    # smooth contact keeps the step one solve: the force limit is decided from the last step
    lagged_limit = bool(smooth and cfg.max_cable_tension is not None and n_c
                        and mode != "force")
    held = t_fixed = None
    v_k = v
    mu_acc = jnp.zeros_like(u) if n_c else jnp.zeros((0, x.shape[-1]), x.dtype)
    p_acc = jnp.zeros_like(x)
    for k in range(cfg.newton_iters):
        x_lin = x if k == 0 else x + h * v_k
        # Cable geometric stiffness T ∂²L/∂x², with the latest non-negative tension estimate.
        t_est = jnp.maximum(tension if k == 0 else -mu_acc / h, 0.0) if n_c else None
        ops = _Ops(body, pb, x_lin, t_est, cs)
        m = ops.m[None]
        fext = m * pb["g"][:, None, :]
        length, grad = cab.lengths_and_tangents(x_lin, body.cable_nodes, body.cable_w,
                                                body.cable_seg)
        jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                                  n_nodes=body.n_nodes)
        jac = functools.partial(cab.jac_apply, grad, body.cable_nodes, body.cable_w)
        if k == 0 and target is not None and cfg.max_cable_speed is not None:
            reach = cfg.max_cable_speed * h
            target = jnp.clip(target, length - reach, length + reach)
        if k == 0:  # f(x_t) − (h + β) T v_t + f_ext − α M v_t
            rhs = h * (ops.force_minus_tangent((h + pb["beta"]) * v) + fext
                       - pb["alpha"] * m * v)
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
        b_sq = _dot(ops.keep(rhs), ops.keep(rhs))
        weight = h * fext * ops.free
        ops.res_scale_sq = jax.lax.stop_gradient(b_sq + _dot(weight, weight) + _TINY)
        # commanded tensions u pull: force = −T ∂L/∂x (force mode)
        cable_force = h * jac_t(u) if (mode == "force" and n_c) else None
        c = None
        if mode == "force" or n_c == 0:
            delta, r = _plain_solve(ops, rhs, delta_c, cable_force, cfg.cg_iters)
            dmu = jnp.zeros_like(mu_acc)
        else:
            c = (target - length) / h - (jac(v) if k == 0 else 0.0)
            free_rows = jnp.ones_like(c)
            if lagged_limit:
                if k == 0:
                    held, t_fixed = _held_cables(cfg.max_cable_tension, tension, length,
                                                 target)
                    rhs = rhs - h * jac_t(t_fixed) * ops.free
                free_rows = 1.0 - held
            if mode == "two_sided":
                active = free_rows
                delta, dmu, r = _kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
            else:  # pull_only: two-pass active set on the sign of the tension
                pred = length + h * jac(v_k)
                active = ((pred > target) | (tension > 0)).astype(c.dtype) * free_rows
                delta, dmu, r = _kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
                active = active * ((-(mu_acc + dmu)) > 0).astype(c.dtype)
                delta, dmu, r = _kkt_solve(ops, grad, rhs, c, active, cfg.cg_iters, delta_c)
            if lagged_limit and k == 0:
                dmu = dmu - h * t_fixed  # held cables report their limited tension
        contact_pass = cs is not None and not smooth and k == 0 and cfg.floor.passes == 2
        clamp_pass = (cfg.max_cable_tension is not None and k == 0 and n_c
                      and mode != "force" and not lagged_limit)
        if contact_pass:
            cs, ops, delta, dmu, r = _second_pass(
                body, pb, ops, cs, grad, rhs0, c, None if c is None else active,
                bool(clamp_pass), (delta, dmu, r), x, v, cable_force)
        elif clamp_pass:
            delta, dmu, r = _force_limit_pass(ops, grad, rhs, c, active, (delta, dmu, r),
                                              delta_c)
        if cfg.rigid_balance and not body.has_fixed:
            delta = _rigid_balance(ops, delta, r)
        v_k = (v_k + delta) * body.free[:, :, None]
        mu_acc = mu_acc + dmu
        if cs is not None and not smooth:
            p_acc = p_acc + cs.constrained(r)
    x_new = x + h * v_k
    if mode == "force":
        new_tension = u
    else:
        new_tension = -mu_acc / h
    if smooth:
        contact_force = cs.force(v_k - v, h)
    elif cs is not None:
        contact_force = con.new_forces(cs, p_acc, v_k, pb["friction"], h)
    # diagnostics only: no derivative (√ at a zero residual would send NaN into gradients)
    rk = jax.lax.stop_gradient(ops.keep(r) * ops.free)
    residual = jnp.sqrt(_dot(rk, rk) / ops.res_scale_sq)
    length_rows = None if (mode == "force" or not n_c) else active
    return (x_new, v_k, new_tension, contact_force, residual,
            _cable_error(body, x_new, target, length_rows, new_tension))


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


def _held_cables(tmax, tension, length, target):
    """The actuator force limit decided from the last step (one solve per step): a cable whose
    last tension reached the limit, pulling (pushing) while still longer (shorter) than its
    target, is held at ±limit this step instead of its length. A cable first exceeding the
    limit does so for one step (its reported tension then shows it) and is held from the
    next. Returns ``(held (C, B) 0/1, held tensions (C, B))``."""
    pull = (tension >= tmax) & (length > target)
    push = (tension <= -tmax) & (length < target)
    held = (pull | push).astype(tension.dtype)
    return held, jnp.where(pull, tmax, -tmax) * held


def _limit_tensions(ops: _Ops, dmu, active):
    """Cables whose first-solve tension −μ/h exceeds the actuator limit: (saturated (C, B),
    their tensions held at the limit (C, B))."""
    h, tmax = ops.h, ops.cfg.max_cable_tension
    t1 = -dmu / h
    saturated = (jnp.abs(t1) > tmax).astype(t1.dtype) * active
    return saturated, jnp.clip(t1, -tmax, tmax) * saturated


def _resolve_limited(ops: _Ops, grad, rhs, c, active, dmu, delta_c):
    """Re-solve with the saturated cables force-controlled at the limit → (δ, μ, r); μ reports
    the limited tensions as −μ/h. ``rhs`` is masked to the free dofs."""
    body, h = ops.body, ops.h
    saturated, t_fixed = _limit_tensions(ops, dmu, active)
    jac_t = functools.partial(cab.jac_transpose_apply, grad, body.cable_nodes, body.cable_w,
                              n_nodes=body.n_nodes)
    rhs2 = (rhs - h * jac_t(t_fixed)) * ops.free
    delta, dmu2, r = _kkt_solve(ops, grad, rhs2, c, active * (1.0 - saturated),
                                ops.cfg.cg_iters, delta_c)
    return delta, dmu2 - h * t_fixed, r


def _force_limit_pass(ops: _Ops, grad, rhs, c, active, first, delta_c):
    """The actuator force limit without a contact re-solve: the re-solve runs only when a cable
    of some copy exceeds the limit (``lax.cond`` on the whole batch; in walking none does, and
    the step stays one linear solve). Inside an outer ``vmap`` of :func:`step_batch` the
    condition becomes a select and both branches run (same results)."""
    delta, dmu, r = first
    saturated, _ = _limit_tensions(ops, dmu, active)
    return jax.lax.cond(jnp.any(saturated > 0),
                        lambda: _resolve_limited(ops, grad, rhs, c, active, dmu, delta_c),
                        lambda: (delta, dmu, r))


def _second_pass(body: Body, pb, ops: _Ops, cs, grad, rhs0, c, active, clamp: bool, first,
                 x, v, cable_force):
    """Second solve of the projected / lagged contact models: add unpredicted floor hits,
    release adhesive contacts, clip the friction patches to their cones, and (``clamp``) hold
    cables of the first solve's ``active`` set beyond the actuator's force limit at it.
    Returns ``(cs, ops, δ, μ, r)``."""
    cfg, h = body.config, body.config.dt
    delta, dmu, r = first
    cs = _materialise_contact(con.refine(
        cfg.floor, cs, body.contact_mask, x, v, v + delta, cs.constrained(r), h,
        pb["friction"], body.contact_patch))
    ops = ops.with_contact(cs)
    delta_c = cs.delta0 * body.free[:, :, None]
    rhs2 = (rhs0 + h * cs.friction) * ops.free
    if c is None:  # force mode or no cables
        delta, r = _plain_solve(ops, rhs2, delta_c, cable_force, cfg.cg_iters)
        return cs, ops, delta, dmu, r
    if clamp:
        delta, dmu, r = _resolve_limited(ops, grad, rhs2, c, active, dmu, delta_c)
    else:
        delta, dmu, r = _kkt_solve(ops, grad, rhs2, c, active, cfg.cg_iters, delta_c)
    return cs, ops, delta, dmu, r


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
        ops = _Ops(body, pb, x)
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
                 contact=jnp.zeros_like(x), diag=Diagnostics(residual=zero, cable_error=zero))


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


@jax.named_scope("layout")
def _to_internal(a):  # (B, N, 3) → (3, N, B)
    return jnp.transpose(a, (2, 1, 0))


@jax.named_scope("layout")
def _from_internal(a):  # (3, N, B) → (B, N, 3)
    return jnp.transpose(a, (2, 1, 0))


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
    pb = _batched_params(params, batch, body.rest_x.dtype)
    x, v, ten, fc, res, err = _step_core(body, pb, _to_internal(state.x),
                                         _to_internal(state.v), state.tension.T, u.T,
                                         _to_internal(state.contact))
    return State(x=_from_internal(x), v=_from_internal(v), t=state.t + body.config.dt,
                 tension=ten.T, contact=_from_internal(fc),
                 diag=Diagnostics(residual=res, cable_error=err))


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
        state = state.replace(diag=Diagnostics(residual=zero, cable_error=zero))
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
    pb = _batched_params(params, xb.shape[0], body.rest_x.dtype)
    f = _from_internal(_Ops(body, pb, _to_internal(xb)).elastic_force())
    return f if x.ndim == 3 else f[0]


def kinetic_energy(body: Body, params: Params, v) -> jnp.ndarray:
    """½ vᵀ M v (kg·mm²/s²) of one copy, v (N, 3)."""
    return 0.5 * params.mass * jnp.sum(body.mass_w[:, None] * v * v)


def potential_energy(body: Body, params: Params, x) -> jnp.ndarray:
    """Elastic (corotational: ½ uᵀ K0 u in each element's rotated frame; neo-Hookean: Ψ) plus
    gravitational energy (kg·mm²/s²) of one copy, x (N, 3)."""
    xi = _to_internal(x[None])
    pb = _batched_params(params, 1, body.rest_x.dtype)
    ops = _Ops(body, pb, xi)
    if body.config.material == "corotational":
        fe = el.corotational_stress_product(ops.F, ops.Q, pb["lam"], pb["mu"], body.vol,
                                            body.grad_n, subtract_identity=True)
        # ½ Σ_e (Qᵀx − X)·K0(Qᵀx − X) = ½ Σ_e Σ_i (x_i − Q X_i)·g_i with g the elastic gradient
        xe = el.gather_elements(xi, body.tets)
        xr = el.matvec(ops.Q[:, :, None], el.gather_elements(
            _to_internal(body.rest_x[None]), body.tets))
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
    xi = _to_internal(xb)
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
