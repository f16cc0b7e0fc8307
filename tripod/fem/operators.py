"""Operators of one linearisation point for a batch of copies: forces, the tangent stiffness,
the implicit system matrix, the constraint filter and the preconditioner application.

Layout: internally every field is (3, N, B), copies last (see :mod:`tripod.fem.elements`);
``to_internal`` / ``from_internal`` convert from and to the public (B, N, 3).
"""

from __future__ import annotations

import copy
import functools

import jax
import jax.numpy as jnp

from tripod.fem import cables as cab
from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem import fused
from tripod.fem.body import Body
from tripod.fem.precond import (
    compressed_apply,
    large_rotations_and_frames,
    node_rotations,
    slot_correction,
    two_level_apply,
)
from tripod.fem.types import Params
from tripod.fem.xla import PLANES_MIN_BATCH, materialise, sparse_matmul

TINY = 1e-30


@jax.named_scope("layout")
def to_internal(a):  # (B, N, 3) → (3, N, B)
    return jnp.transpose(a, (2, 1, 0))


@jax.named_scope("layout")
def from_internal(a):  # (3, N, B) → (B, N, 3)
    return jnp.transpose(a, (2, 1, 0))


def dot(a, b):
    """Per-copy inner products of (…, B) fields → (B,)."""
    return jnp.sum(a * b, axis=tuple(range(a.ndim - 1)))


def batched_params(params: Params, batch: int, dtype):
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


class Ops:
    """Operators of one linearisation point, for a batch (all fields (3, N, B)). With
    ``slots=False`` the preconditioner has no contact-slot correction until
    :meth:`with_slots` adds one (the step picks its roaming-slot tier around the solve only)."""

    def __init__(self, body: Body, pb, x, cable_tension=None, contact=None, slots: bool = True):
        cfg = body.config
        self.contact = contact  # con.ContactSet or None
        # (C, B) ≥ 0 tensions for the cables' geometric stiffness, and its segment geometry
        # (x only): once per linearisation, into memory (the products outside the CG loop
        # recomputed both, tensions transposed, for each of their 3 × 990 outputs: 46 against
        # 4 µs per copy-step at 1,024 copies)
        self.cable_tension, self.cable_segments = cable_tension, None
        if cable_tension is not None:
            segments = cab.segment_frames(x, body.cable_nodes, body.cable_w, body.cable_seg)
            self.cable_tension, self.cable_segments = materialise((cable_tension, segments))
        self.body, self.pb, self.cfg = body, pb, cfg
        # the C++ kernels (element products, rotations, slot factor, cable points) or XLA's
        self.fused = fused.resolve(cfg.element_kernel) == "fused"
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
        # the warped matrix of a body with no fixed nodes is made rigid-invariant (see
        # ``_no_rigid``): the shape about its centroid and the inverse of its second moment
        self.rigid = None
        if cfg.tangent == "warped" and not body.has_fixed:
            y = x - jnp.mean(x, axis=1, keepdims=True)
            self.rigid = (y, el.inverse3(el.second_moment(y)))
        self.F = F
        if cfg.rotation == "large" and self.fused:
            # one C++ pass (the XLA form gathers, transposes and scatters in separate passes)
            self.Q, self.R = fused.rotations_and_frames(
                large_rotations_and_frames, x, body.tets, body.rest_frame, body.vol / 4.0,
                body.node_vol_inv)
        else:
            self.Q = el.rotations(F, xe, body.rest_frame, cfg.rotation)
            self.R = node_rotations(body, self.Q)
        # sliced once per linearisation, not per CG iteration (for a few copies the stacked
        # arrays are faster: 1 copy of the leg ran 35 % slower on planes; SimConfig.
        # element_layout says why forward-mode programs choose "stacked")
        big = cfg.element_layout == "planes" or (cfg.element_layout == "auto"
                                                 and x.shape[-1] >= PLANES_MIN_BATCH)
        self.Qp = el.planes(self.Q) if big else self.Q
        self.Rp = el.planes(self.R) if big else self.R
        self.grad = el.grad_planes if big else el.grad_field
        self.slots = self._slots(body, contact) if slots else None

    def _slots(self, body: Body, contact):
        """The contact-slot correction of ``body`` for ``contact`` at these node frames, or
        None (no contact, or a body without slots: make_body gives those a shared P0)."""
        if contact is None or not body.contact_slots:
            return None
        return slot_correction(body, contact, self.R, self.fused)

    def with_slots(self, body: Body):
        """The same linearisation with the contact-slot correction of ``body`` (this body
        with other roaming-slot settings: see :func:`tripod.fem.pipeline._slot_tiers`), for an
        ``Ops`` made with ``slots=False``."""
        new = copy.copy(self)
        new.body = body
        new.slots = self._slots(body, self.contact)
        return new

    def with_contact(self, contact):
        """The same linearisation with another contact active set (rotations and forces are
        not recomputed)."""
        new = copy.copy(self)
        new.contact = contact
        new.slots = self._slots(self.body, contact) if self.slots is not None else None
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
            return -self._element_product(self.x + w, subtract_identity=True)
        return self.elastic_force() - self.tangent(w)

    def _element_product(self, p, subtract_identity: bool):
        """``Σ_e Q_e K0_e (Q_eᵀ p_e − X_e)`` (positions p, ``subtract_identity``) or
        ``Σ_e Q_e K0_e Q_eᵀ p_e`` (directions p) summed into nodes, (3, N, B): XLA's element
        kernel, or the fused C++ pass where ``SimConfig.element_kernel`` resolves to it (same
        values, :func:`tripod.fem.fused.resolve`)."""
        b, pb = self.body, self.pb
        xla = functools.partial(el.element_product, n_nodes=self.n,
                                planes_=self.grad is el.grad_planes,
                                subtract_identity=subtract_identity)
        if self.fused:
            return fused.corot_product(xla, p, self.Q, pb["lam"], pb["mu"], b.tets, b.grad_n,
                                       b.vol, 1.0 if subtract_identity else 0.0)
        return xla(p, self.Qp, pb["lam"], pb["mu"], b.tets, b.grad_n, b.vol)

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
            q = el.tmatvec(self.Rp, self._no_rigid(p)).reshape(3 * self.n, -1)
            kq = pb["lam"] * sparse_matmul(b.k_lam, q) + pb["mu"] * sparse_matmul(b.k_mu, q)
            return self._no_rigid(el.matvec(self.Rp, kq.reshape(3, self.n, -1)))
        if cfg.material == "corotational":
            return self._element_product(p, subtract_identity=False)
        return jax.jvp(jax.grad(self._nh_energy), (self.x,), (p,))[1]

    def _no_rigid(self, p):
        """p (3, N, B) less its Euclidean projection Z (ZᵀZ)⁻¹ Zᵀ p on the rigid modes Z of
        the current shape (translations, rotations about the centroid), for the warped
        tangent of a body with no fixed nodes (p unchanged otherwise). ``Π R K0 Rᵀ Π`` with
        this projector Π is exactly translation and rotation invariant, so the linearised step
        conserves linear and angular momentum: ``R K0 Rᵀ`` alone is neither once node
        rotations differ (in free flight its step turned the walking robot by tens of degrees
        within a second, ``experiments/README.md``). With the centroid as origin ZᵀZ is
        block-diagonal: N I for the translations, J = Σ (|y|² I − y yᵀ) for the rotations."""
        if self.rigid is None:
            return p
        y, j_inv = self.rigid
        torque = jnp.sum(jnp.cross(y, p, axis=0), axis=1)  # Σ y × p (3, B)
        w = el.matvec(j_inv, torque)  # the rotation's angular coefficient (3, B)
        return p - jnp.mean(p, axis=1, keepdims=True) - jnp.cross(w[:, None], y, axis=0)

    def system(self, p):
        """A p = (1 + hα) M p + h (h + β) T p (+ the cables' geometric stiffness and the
        smooth contact's D) on free dofs, identity on fixed ones."""
        h, pb = self.h, self.pb
        pf = p * self.free
        ap = (1.0 + h * pb["alpha"]) * self.m * pf + h * (h + pb["beta"]) * self.tangent(pf)
        if self.cable_tension is not None:
            b = self.body
            ap = ap + h * h * cab.hessian_apply(self.cable_segments, b.cable_nodes, b.cable_w,
                                                self.cable_tension, pf, self.n, self.fused)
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
        the constrained components filtered out before and after (``S P S``). Without the
        dense inverse: node blocks, with the coarse space if the body has one."""
        b = self.body
        R = self.Rp if r.ndim == 3 else self.R[:, :, :, None, :]
        q = el.tmatvec(R, self.keep(r))
        if b.dense_precond:
            q2 = q.reshape(3 * self.n, -1)
            z = (compressed_apply(b.precond_blocks, q2) if b.precond_blocks.active
                 else b.precond @ q2)
            return self.finish_precond(el.matvec(R, z.reshape(q.shape)))
        pc = b.precond[..., None] if r.ndim == 3 else b.precond[..., None, None]
        if b.precond_coarse.shape[1]:  # two-level: node blocks plus the coarse space
            z = two_level_apply(
                lambda x: el.matvec(pc, x.reshape(q.shape)).reshape(x.shape),
                b.precond_coarse, b.precond_coarse_inv,
                q.reshape(3 * self.n, -1)).reshape(q.shape)
        else:
            z = el.matvec(pc, q)
        return self.finish_precond(el.matvec(R, z))

    def finish_precond(self, a):
        """From ``a = P r'`` (r' already filtered) to the preconditioned vector: the Woodbury
        correction for contacts on the slot nodes, then the filter."""
        if self.slots is not None:
            a = a - self.slots.correction(a, self.Rp if a.ndim == 3 else self.R)
        return self.keep(a)
