"""The shared preconditioner and its per-step corrections.

The nominal preconditioner is built once per body (host numpy, :func:`nominal_inverse`): the
exact dense inverse of the rest system matrix ``A0 = (1 + hα) M + h (h + β) K0`` at nominal
parameters, or its 3×3 node blocks' inverses (block-Jacobi) above ``SimConfig.dense_max_dofs``.
Above the limit the node blocks get a coarse space of the rest matrix's lowest eigenmodes
(:func:`coarse_space`, the two-level preconditioner).
Per step it is rotated by per-node frames (:func:`node_rotations`), and corrected exactly for
contacts on a small static node set by a Woodbury update (:class:`SlotCorrection`), whose
factor needs a triangular inverse (:func:`lower_inverse`); contacts off that set get roaming
slots, in big batches only for the copies that have such contacts (:class:`RoamingSubset`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.cluster.vq
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem import fused
from tripod.fem.xla import materialise

#: Batches at least this big (copies) build the roaming slots for a share of their copies
#: only (``make_body(contact_roaming_share=...)``, :class:`RoamingSubset`); smaller ones for
#: every copy, in one program (the subset's step compiles the full one too, as its fallback).
ROAMING_SUBSET_MIN_BATCH = 64


def nominal_inverse(k0, mass_node, free3, h: float, alpha: float, beta: float, dense: bool):
    """Inverse of the nominal rest system matrix ``(1 + hα) M + h (h + β) K0`` with rows and
    columns of fixed dofs replaced by the identity.

    Args:
      k0: scipy sparse (3N, 3N) rest stiffness (kg/s², node-major dofs: component-major blocks
        of N).
      mass_node: (N,) node masses (kg). free3: (3, N) 1 on free dofs, 0 on fixed ones.
      dense: the full (3N, 3N) inverse (1/kg), else the (3, 3, N) inverses of the node blocks.
    """
    n = free3.shape[1]
    if dense:
        free_dof = free3.reshape(-1)
        a0 = h * (h + beta) * k0.toarray()
        a0[np.diag_indices(3 * n)] += (1 + h * alpha) * np.tile(mass_node, 3)
        a0 = a0 * free_dof[:, None] * free_dof[None, :]
        a0[np.diag_indices(3 * n)] += 1.0 - free_dof
        precond = np.linalg.inv(a0)
        return 0.5 * (precond + precond.T)
    diag_blocks = np.zeros((n, 3, 3))
    k0c = k0.tocoo()
    same = (k0c.row % n) == (k0c.col % n)
    np.add.at(diag_blocks, (k0c.row[same] % n, k0c.row[same] // n, k0c.col[same] // n),
              k0c.data[same])
    a0 = h * (h + beta) * diag_blocks + (1 + h * alpha) * mass_node[:, None, None] * np.eye(3)
    fr = free3.T  # (N, 3)
    a0 = a0 * fr[:, :, None] * fr[:, None, :] + np.eye(3) * (1.0 - fr)[:, :, None]
    return np.linalg.inv(a0).transpose(1, 2, 0)  # (3, 3, N)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Compressed:
    """The dense preconditioner as blocks of node clusters: ``P = Πᵀ (D + U S Uᵀ) Π`` with Π
    the permutation that makes each cluster's dofs contiguous, D the clusters' diagonal blocks,
    U = diag(U_i) each cluster's basis of its coupling to the others and S (K, K) the coupling
    in those bases (zero diagonal blocks). Built by :func:`compress`; applied by
    :func:`compressed_apply`. Empty (no blocks) where the dense product is used.

    Fields: perm, iperm (3N,) int32; blocks: per cluster (n_i, n_i); bases: (n_i, k_i);
    coupling: (K, K), K = Σ k_i (1/kg)."""

    perm: jnp.ndarray
    iperm: jnp.ndarray
    blocks: tuple
    bases: tuple
    coupling: jnp.ndarray

    def tree_flatten(self):
        return (self.perm, self.iperm, self.blocks, self.bases, self.coupling), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)

    @property
    def active(self) -> bool:
        return len(self.blocks) > 0

    @classmethod
    def cast(cls, c: Compressed | None, dtype) -> Compressed:
        """As device arrays of ``dtype`` (indices int32); None → empty."""
        if c is None:
            return cls(jnp.zeros(0, jnp.int32), jnp.zeros(0, jnp.int32), (), (),
                       jnp.zeros((0, 0), dtype))

        def f(a):
            return jnp.asarray(a, dtype)

        return cls(jnp.asarray(c.perm, jnp.int32), jnp.asarray(c.iperm, jnp.int32),
                   tuple(map(f, c.blocks)), tuple(map(f, c.bases)), f(c.coupling))


def compress(p0, nodes, tol: float | None, nodes_per_cluster: int = 64,
             max_cost: float = 0.5, spectrum: float = 0.02):
    """Compress the dense preconditioner ``p0`` (3N, 3N) by node clusters (k-means of the rest
    ``nodes`` (N, 3), about ``nodes_per_cluster`` each). A cluster's coupling to the rest of
    the body ``p0[d_i, ¬d_i]`` is kept in its left singular vectors above ``tol · ‖p0‖₂``:
    the inverse of an elastic body is a smooth Green's function, and the robot's legs meet the
    platform through narrow joints, so the coupling has low rank (tripod_coarse: 6 clusters of
    84–381 dofs, ranks 22–68 at 5e-7, 0.33 of the dense product's multiply-adds).

    Returns ``(p, compressed)``: ``p`` the dense form of the compressed matrix (symmetric; the
    contact slots and the cable columns take their columns from it, so that every part of the
    solve uses one preconditioner) and its :class:`Compressed` factors; or ``(p0, None)``
    where compression is off (``tol`` None), saves less than ``1 − max_cost`` of the dense
    product, or moves an eigenvalue of ``p0⁻¹ p`` more than ``spectrum`` from 1.
    """
    n3 = p0.shape[0]
    n = n3 // 3
    c = int(round(n / nodes_per_cluster))
    if tol is None or c < 2:
        return p0, None
    _, label = scipy.cluster.vq.kmeans2(np.asarray(nodes, np.float64), c, minit="++", seed=0)
    groups = [np.flatnonzero(label == i) for i in range(c)]
    groups = [g for g in groups if len(g)]
    dofs = [np.concatenate([k * n + g for k in range(3)]) for g in groups]
    scale = np.linalg.norm(p0, 2)
    bases = []
    for i, d in enumerate(dofs):
        rest = np.concatenate([e for j, e in enumerate(dofs) if j != i])
        u, sv, _ = np.linalg.svd(p0[np.ix_(d, rest)], full_matrices=False)
        bases.append(u[:, sv > tol * scale])
    sizes, ranks = [len(d) for d in dofs], [b.shape[1] for b in bases]
    cost = (sum(m * m for m in sizes) + 2 * sum(m * k for m, k in zip(sizes, ranks, strict=True))
            + sum(ranks) ** 2) / n3 ** 2
    if cost > max_cost:
        return p0, None
    perm = np.concatenate(dofs)
    big_u = scipy.linalg.block_diag(*bases)  # (3N, K) in the permuted order
    pp = p0[np.ix_(perm, perm)]
    coupling = big_u.T @ pp @ big_u
    ko = np.cumsum([0] + ranks)
    for i in range(len(dofs)):
        coupling[ko[i]:ko[i + 1], ko[i]:ko[i + 1]] = 0.0
    coupling = 0.5 * (coupling + coupling.T)
    dense = big_u @ coupling @ big_u.T
    off = np.cumsum([0] + sizes)
    blocks = []
    for i in range(len(dofs)):
        blk = pp[off[i]:off[i + 1], off[i]:off[i + 1]]
        dense[off[i]:off[i + 1], off[i]:off[i + 1]] = blk
        blocks.append(blk)
    iperm = np.argsort(perm)
    p = dense[np.ix_(iperm, iperm)]
    chol = np.linalg.cholesky(np.linalg.inv(p0))  # p0⁻¹ = L Lᵀ: eig(p0⁻¹ p) = eig(Lᵀ p L)
    eig = np.linalg.eigvalsh(chol.T @ p @ chol)
    if eig.min() < 1.0 - spectrum or eig.max() > 1.0 + spectrum:
        return p0, None
    return p, Compressed(perm.astype(np.int32), iperm.astype(np.int32), tuple(blocks),
                         tuple(bases), coupling)


def compressed_apply(cp: Compressed, q):
    """``P q`` for q (3N, M) from the :class:`Compressed` factors: per cluster one diagonal
    block and one basis product each way, and one product with the coupling (the clusters are
    few and static, so they are unrolled)."""
    qp = q[cp.perm]
    off = np.cumsum([0] + [b.shape[0] for b in cp.blocks])
    parts = [qp[off[i]:off[i + 1]] for i in range(len(cp.blocks))]
    t = cp.coupling @ jnp.concatenate([u.T @ x for u, x in zip(cp.bases, parts, strict=True)])
    ko = np.cumsum([0] + [u.shape[1] for u in cp.bases])
    y = jnp.concatenate([d @ x + u @ t[ko[i]:ko[i + 1]] for i, (d, u, x) in enumerate(
        zip(cp.blocks, cp.bases, parts, strict=True))])
    return y[cp.iperm]


def coarse_space(k0, mass_node, free3, h: float, alpha: float, beta: float, modes: int):
    """The two-level preconditioner's coarse space: the ``modes`` lowest eigenpairs of the
    nominal rest system matrix ``A0 = (1 + hα) M + h (h + β) K0`` on the free dofs.

    With U (3N, k) those eigenvectors (orthonormal, zero on fixed dofs), A0 U = U Λ, and D⁻¹
    the 3×3 node-block inverses, the preconditioner (applied in rotated node frames like the
    dense one) is the balanced form ``U Λ⁻¹ Uᵀ + (I − U Uᵀ) D⁻¹ (I − U Uᵀ)``: symmetric
    positive definite, exact on span(U), node blocks on its complement. Node blocks alone
    smooth the stiff local errors but barely touch the slow global ones (a slender body's
    bending), which the coarse modes solve exactly.

    Args:
      k0: scipy sparse (3N, 3N) rest stiffness (component-major dofs).
      mass_node: (N,) node masses (kg). free3: (3, N) 1 on free dofs.
      modes: k, capped at the free dofs less one.

    Returns:
      ``(U (3N, k), 1/λ (k,))`` in 1/kg.
    """
    free_dof = free3.reshape(-1) > 0
    idx = np.flatnonzero(free_dof)
    n_dofs = free3.size
    a0 = h * (h + beta) * k0 + scipy.sparse.diags(np.tile((1 + h * alpha) * mass_node, 3))
    a0 = a0.tocsr()[idx][:, idx]
    k = int(min(modes, len(idx) - 1))
    if k < 1:
        raise ValueError(f"the two-level preconditioner needs at least 2 free dofs, got "
                         f"{len(idx)}")
    if len(idx) <= 2000:  # small: all eigenpairs (eigsh needs k < n and is slower here)
        lam, vec = np.linalg.eigh(a0.toarray())
        lam, vec = lam[:k], vec[:, :k]
    else:  # shift-invert about 0 (one sparse LU); a fixed start vector: deterministic
        lam, vec = scipy.sparse.linalg.eigsh(a0.tocsc(), k=k, sigma=0.0, which="LM",
                                             v0=np.ones(len(idx)))
    u = np.zeros((n_dofs, k))
    u[idx] = vec
    return u, 1.0 / lam


def two_level_apply(node_blocks, u, inv_lam, q):
    """The two-level preconditioner (:func:`coarse_space`) on q (3N, m), numpy or jax:
    ``U Λ⁻¹ Uᵀ q + (I − UUᵀ) D⁻¹ (I − UUᵀ) q`` in three thin products with U.

    Args:
      node_blocks: ``D⁻¹`` as a function of a (3N, m) array; u: (3N, k); inv_lam: (k,).
    """
    c = u.T @ q  # (k, m)
    w = node_blocks(q - u @ c)
    return w + u @ (c * inv_lam[:, None] - u.T @ w)


def two_level_columns(blocks, u, inv_lam, dofs):
    """Columns of the two-level preconditioner at ``dofs`` (m,), as a (3N, m) array (host
    numpy, float64): ``P e_d`` for each listed dof d. blocks: (3, 3, N) node-block inverses."""
    n3, m = u.shape[0], len(dofs)
    e = np.zeros((n3, m))
    e[dofs, np.arange(m)] = 1.0
    return two_level_apply(lambda x: np.einsum("abn,bnm->anm", blocks, x.reshape(
        3, n3 // 3, m)).reshape(n3, m), u, inv_lam, e)


def slot_columns(columns, n: int, slot_nodes):
    """The shared preconditioner's columns at the slot nodes' dofs (3N, 3S), component-major
    (column c·S + j is component c of node ``slot_nodes[j]``), and its block between those
    dofs (3S, 3S), in the same order; ``columns(dofs) → (3N, m)`` gives its columns."""
    dofs = (slot_nodes[None, :] + n * np.arange(3)[:, None]).reshape(-1)
    cols = columns(dofs)
    return cols, cols[dofs]


class SlotCorrection:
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

    ``body.contact_roaming_slots`` = K appends K slots per copy, chosen each step among the
    contact nodes off the static set (the K stiffest contacts). Their P0 columns are not in
    the shared (3N × 3S) block: they are gathered per copy once per linearisation, (B, 3K,
    3N), and each application adds one batched mat-vec with them.
    """

    @jax.named_scope("slot_factor")
    def __init__(self, body, cs, R, fused_kernels: bool = False):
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
        smooth = isinstance(cs, con.SmoothContact)
        self.n_roam = k = body.contact_roaming_slots
        if k:  # the K stiffest contacts off the static set, per copy
            _, pick = jax.lax.top_k(roaming_score(body, cs).T, k)
            idx_r = body.roam_nodes[pick.T]  # (K, B)
            idx = jnp.concatenate([idx, idx_r], 0)
        self.loc, self.idx, self.body_nodes = loc, idx, nodes
        if smooth:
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
        rs = (R[:, :, nodes] if self.static and not k
              else jnp.take_along_axis(R, idx[None, None], 2))
        self.rs = rs
        t = el.mm(self.proj, rs)  # T = Π R  (3, 3, F, B)
        self.p0s = body.precond_slot_cols  # (3N, 3S)
        # P0 between the slots, component-major (B or 1, 3F, 3F): shared for the static set,
        # gathered per copy for a per-copy choice of slots and for the roaming ones
        if self.static:
            g = body.precond_slot_block[None]
        else:
            dof = (jnp.arange(3)[None, :, None] * nodes.shape[0] + loc.T[:, None, :]).reshape(
                batch, -1)
            g = body.precond_slot_block[dof[:, :, None], dof[:, None, :]]  # (B, 3F, 3F)
        if k:
            g, self.cols_r = _with_roaming_blocks(body, g, idx, k)
        f = idx.shape[0]
        # W = T P0_ss Tᵀ + (I − Π), batch-first (B, 3, F, 3, F), as sums of products of arrays
        # whose last axis is a slot (contiguous rows: the 3×3 blocks' strided planes ran this
        # as scalar code, 160 µs per copy-step at 1,024 copies)
        gb = g.reshape(g.shape[0], 3, f, 3, f)
        # T into memory: fused into W's build, each of W's entries recomputed its six T
        # entries from Π and R (the projected contact's two builds: 165 µs per copy-step each
        # at 1,024 copies, < 55 µs with this)
        tb = materialise(jnp.transpose(t, (3, 0, 1, 2)))  # (B, 3, 3, F)
        tg = sum(tb[:, :, c, :, None, None] * gb[:, None, c] for c in range(3))  # T P0
        w = sum(tg[:, :, :, d, None, :] * tb[:, None, None, :, d, :] for d in range(3))
        diag = jnp.transpose(rest, (3, 0, 1, 2))  # (B, 3, 3, F)
        w = w + diag[:, :, None, :, :] * jnp.eye(f, dtype=dt)[None, None, :, None, :]
        w = w.reshape(-1, 3 * f, 3 * f)
        # W = L Lᵀ; keep L⁻¹ (batch-leading (B, 3F, 3F)) and apply W⁻¹ = L⁻ᵀ L⁻¹ as two
        # batched mat-vecs (see ``correction``): one triangular inverse per linearisation
        # instead of the two triangular solves of a full inverse. W is symmetric to round-off
        # (P0's block is) and LAPACK reads one triangle: ``jnp.linalg.cholesky``'s (W + Wᵀ)/2
        # read W transposed into LAPACK's column-major layout (21 against 14 µs per
        # copy-step at 64 copies). The fused kernels do both in one C++ pass with eight
        # copies in the vector lanes (~40 → ~6 µs per copy-step at 1,024 copies)
        self.fused = fused_kernels
        self.l_inv = (fused.cholesky_inverse(cholesky_lower_inverse, w) if fused_kernels
                      else cholesky_lower_inverse(w))

    @jax.named_scope("slot_correction")
    def correction(self, a, R):
        """``P Cᵀ (C P Cᵀ)⁻¹ C a`` for a = P r' (3, N, B) or (3, N, M, B)."""
        q = self.slot_values(self._at_slots(a))
        f0 = self.idx.shape[0] - self.n_roam
        z = self._through_candidates(q[:, :f0], a.shape)
        if self.n_roam:
            z = z + self.roaming_part(q[:, f0:], a.shape)
        return el.matvec(R[:, :, :, None, :] if a.ndim == 4 else R, z)

    def slot_values(self, a_s):
        """``Rᵀ Π W⁻¹ Π a`` at the slots (3, F, B) or (3, F, M, B) from a = P r' there (the
        same shape): what the P0 columns at the slots multiply."""
        f = self.idx.shape[0]
        proj, rs = ((self.proj, self.rs) if a_s.ndim == 3
                    else (self.proj[:, :, :, None], self.rs[:, :, :, None]))
        ca = el.matvec(proj, a_s)  # (3, F, [M,] B)
        if self.fused:  # both triangular products in one C++ pass, copies minor throughout
            y = fused.slot_solve(self.l_inv, ca.reshape(3 * f, -1, ca.shape[-1]))
            return el.tmatvec(rs, el.matvec(proj, y.reshape(ca.shape)))
        if a_s.ndim == 4:
            m = a_s.shape[2]
            # the two triangular products batch-leading, (B, 3F, M), between one transpose in
            # and one out: under vmap over the M columns the gather, the transpose and the
            # product fused into one loop that read the columns element by element (90 µs
            # per copy-step at 1,024 copies, against 30 µs)
            ct = materialise(jnp.transpose(materialise(ca).reshape(3 * f, m, -1), (2, 0, 1)))
            y = jnp.einsum("bkl,blm->bkm", self.l_inv, ct)
            y = jnp.einsum("blk,blm->bkm", self.l_inv, y)  # W⁻¹ C a
            y = materialise(jnp.transpose(y, (1, 2, 0))).reshape(ca.shape)
            return el.tmatvec(rs, el.matvec(proj, y))
        # A batched matmul, not a broadcast multiply-and-sum: under a vmap over columns (how
        # the M-column case once ran) XLA CPU in jaxlib 0.10.2 miscompiles that sum for
        # batches of a few hundred copies and more (jax-ml/jax#39103; copies stopped being
        # independent at B >= 400; tested in tests/fem/test_contact.py). It was also 3x faster.
        y = jnp.einsum("bkl,lb->kb", self.l_inv, ca.reshape(3 * f, -1))
        y = jnp.einsum("blk,lb->kb", self.l_inv, y).reshape(ca.shape)  # W⁻¹ C a
        return el.tmatvec(rs, el.matvec(proj, y))  # Rᵀ Π y at the slot nodes

    def roaming_part(self, q_r, shape):
        """``P0 Cᵣᵀ q_r``: the roaming slots' values q_r (3, K, B) or (3, K, M, B) through
        their own P0 columns, (B, 3K, 3N) per copy, before the node rotations → ``shape``."""
        k = self.n_roam
        if q_r.ndim == 4:  # all M columns in one product: the roaming columns are read once
            # into memory copies-minor by a transpose of its own: fused into the sum with the
            # static part, the batched product's (B, M, 3N) output was read transposed, element
            # by element (150 µs per copy-step at 1,024 copies)
            m = q_r.shape[2]
            return materialise(jnp.einsum("bkn,bkm->nmb", self.cols_r, jnp.moveaxis(
                q_r.reshape(3 * k, m, -1), -1, 0))).reshape(shape)
        # a batched mat-vec as a sum along the contiguous rows (XLA CPU's batched dot ran it
        # at < 1 GFLOP/s, 45 µs per copy-step and application at 1,024 copies), transposed on
        # its own
        qr = q_r.reshape(3 * k, -1)
        zr = sum(self.cols_r[:, j] * qr[j][:, None] for j in range(3 * k))  # (B, 3N)
        return materialise(zr.T).reshape(shape)

    def _at_slots(self, a):
        """A node field (3, N, B) or (3, N, M, B) at the slot nodes, (3, F, ...)."""
        if self.static and not self.n_roam:
            return a[:, self.body_nodes]
        idx = self.idx[None] if a.ndim == 3 else self.idx[None, :, None]
        return jnp.take_along_axis(a, jnp.broadcast_to(idx, (3, idx.shape[1]) + a.shape[2:]),
                                   1)

    def _through_candidates(self, q, shape):
        """``P0 Cᵀ q`` for the candidate slots' values q (3, F0, B) or (3, F0, M, B) (the roaming
        ones apart), before the node rotations: only the candidates' columns of P0, (3N ×
        3S), not (3N)². → an array of ``shape``."""
        if not self.static:  # a per-copy choice of slots onto the candidates (zero elsewhere)
            q = (self._to_candidates(q) if q.ndim == 3
                 else jax.vmap(self._to_candidates, 2, 2)(q))
        return (self.p0s @ q.reshape(self.p0s.shape[1], -1)).reshape(shape)

    def _to_candidates(self, q):
        """Slot values (3, F0, B) of a per-copy slot choice onto the static candidates
        (3, S, B) (zero where no slot is)."""
        s = self.p0s.shape[1] // 3
        bidx = jnp.arange(q.shape[-1])[None, :]
        return jnp.zeros((3, s, q.shape[-1]), q.dtype).at[:, self.loc, bidx].add(q)


def roaming_score(body, cs):
    """How stiff each contact off the static slot set is, (E, B) over ``body.roam_nodes``
    (no derivative): the trace of D for the smooth contact (kg), 1 on active nodes of the
    projected one; 0 where a node carries no contact."""
    score = (cs.kn + cs.ka) if isinstance(cs, con.SmoothContact) else cs.act
    return jax.lax.stop_gradient(score[body.roam_nodes])


def roaming_need(body, cs):
    """Each copy's summed :func:`roaming_score` (B,): > 0 where a copy touches off the static
    slot set, i.e. needs its roaming slots; :class:`RoamingSubset` takes the largest."""
    return jnp.sum(roaming_score(body, cs), 0)


def roaming_copies(body, batch: int) -> int | None:
    """How many of ``batch`` copies get the roaming slots (:class:`RoamingSubset`), or None
    when every copy does (no roaming slots, ``contact_roaming_share`` = 1, a batch below
    :data:`ROAMING_SUBSET_MIN_BATCH`, or a share that rounds up to the whole batch)."""
    if not body.contact_roaming_slots or body.contact_roaming_share >= 1.0:
        return None
    if batch < ROAMING_SUBSET_MIN_BATCH:
        return None
    c = math.ceil(body.contact_roaming_share * batch)
    return c if c < batch else None


#: The larger subset tried before roaming slots for every copy, as a multiple of
#: ``contact_roaming_share`` (see :func:`roaming_shares`).
ROAMING_SHARE_STEP = 4


def roaming_shares(body, batch: int) -> tuple:
    """The roaming shares a step of ``batch`` copies may use, smallest first: the body's
    share and :data:`ROAMING_SHARE_STEP` times it, each while it leaves out some copies (see
    :func:`roaming_copies`); () when every copy gets the roaming slots. The step takes the
    first whose subset holds every copy that touches off the static slot set, else roaming
    slots for all (and none when no copy touches off the set). So a burst of such copies
    costs the larger subset, not the whole batch (the bench's first jump of random commands
    from the settled state puts the leg sides of 5 % of the robots in contact for one step)."""
    out, sizes = [], []
    for share in (body.contact_roaming_share,
                  min(body.contact_roaming_share * ROAMING_SHARE_STEP, 1.0)):
        c = roaming_copies(body.replace(contact_roaming_share=share), batch)
        if c is not None and c not in sizes:
            out.append(share)
            sizes.append(c)
    return tuple(out)


def slot_correction(body, cs, R, fused_kernels: bool = False):
    """The step's contact-slot correction: :class:`RoamingSubset` when only some copies get
    roaming slots (:func:`roaming_copies`), else :class:`SlotCorrection`; with
    ``fused_kernels`` the factor's Cholesky and inverse in one C++ pass
    (:func:`tripod.fem.fused.cholesky_inverse`)."""
    copies = roaming_copies(body, R.shape[-1])
    if copies is None:
        return SlotCorrection(body, cs, R, fused_kernels)
    return RoamingSubset(body, cs, R, copies, fused_kernels)


class RoamingSubset:
    """Roaming slots for C of the B copies: the C with the stiffest contacts off the static
    slot set (:func:`roaming_need`).

    Every copy gets the static slots (:class:`SlotCorrection` without roaming slots); the C
    copies get a factor of their own for static and roaming slots together, and their slot
    values replace the static ones. A copy with no contact off the static set has nothing
    for a roaming slot to correct (its roaming slots would hold D = 0), so as long as at most
    C copies touch off the set (the step checks this and otherwise takes a larger subset or
    the roaming slots for every copy: ``lax.cond`` in :func:`tripod.fem.pipeline.
    _slot_tiers`) the preconditioner is the full one for every copy, and the roaming slots'
    per-copy columns, (3K × 3N) each, are gathered for C copies instead of B.

    Only slot values move between the batch and the subset: the C copies' values at their
    slots are gathered from the batch's field, their static slots' values are written into
    the batch's (3S, B) before the shared product with P0's slot columns, and their roaming
    part (3N, [M,] C) is scatter-added into the C copies' columns. (Gathering whole fields
    into the subset and scattering its corrections back along the copies-minor axis ran at
    0.1 GB/s: 13 µs per copy-step for the cable columns' 9-column field at 128 of 1,024
    copies. The roaming part once went in through a one-hot (C, B) product instead, whose
    cost grows as C·B: at 512 of 4,096 copies 49 µs per copy-step for the 9 columns against
    25 for the scatter.)
    """

    def __init__(self, body, cs, R, copies: int, fused_kernels: bool = False):
        if not isinstance(cs, con.SmoothContact):
            raise ValueError("roaming slots for a share of the copies need the smooth contact")
        _, self.sub = jax.lax.top_k(roaming_need(body, cs), copies)  # (C,)

        def take(a):
            return jnp.take(a, self.sub, axis=-1)

        names = [f.name for f in dataclasses.fields(cs) if f.name != "normal"]
        cs_sub = dataclasses.replace(cs, **{k: take(getattr(cs, k)) for k in names})
        self.static = SlotCorrection(body.replace(contact_roaming_slots=0), cs, R,
                                     fused_kernels)
        self.full = SlotCorrection(body, cs_sub, take(R), fused_kernels)

    @jax.named_scope("slot_correction")
    def correction(self, a, R):
        """``P Cᵀ (C P Cᵀ)⁻¹ C a`` for a = P r' (3, N, B) or (3, N, M, B), R the node frames
        of all B copies (see :meth:`SlotCorrection.correction`)."""
        st, full = self.static, self.full
        f0 = st.idx.shape[0]
        q = st.slot_values(st._at_slots(a))  # (3, S, [M,] B)
        if a.ndim == 3:  # the subset's slots, (3, F, C)
            a_f = a[:, full.idx, self.sub[None, :]]
        else:  # indexed (F, C, 3, M) → (3, F, M, C)
            a_f = jnp.transpose(a[:, full.idx, :, self.sub[None, :]], (2, 0, 3, 1))
        q_f = full.slot_values(a_f)  # (3, F, [M,] C)
        q = q.at[..., self.sub].set(q_f[:, :f0])
        z = st._through_candidates(q, a.shape)
        zr = full.roaming_part(q_f[:, f0:], a.shape[:-1] + (self.sub.shape[0],))
        z = z.reshape(-1, z.shape[-1]).at[:, self.sub].add(
            zr.reshape(-1, zr.shape[-1]), unique_indices=True).reshape(a.shape)
        return el.matvec(R[:, :, :, None, :] if a.ndim == 4 else R, z)


def _with_roaming_blocks(body, g, idx, k: int):
    """The slot matrix's P0 block with the K roaming slots appended, and the roaming slots'
    P0 columns.

    Args:
      g: (1 or B, 3F0, 3F0) P0 between the first F0 slots, component-major.
      idx: (F0 + K, B) slot node ids, the roaming ones last.
    Returns:
      ``(block (B, 3F, 3F), columns (B, 3K, 3N))``: P0 between all slots, component-major
      over all F = F0 + K (row c·F + i: component c of slot i), and the roaming slots' P0
      columns, component-major (column c·K + j: component c of the j-th).
    """
    n = body.n_nodes
    batch = idx.shape[1]
    f0 = idx.shape[0] - k
    dof = jnp.transpose(jnp.arange(3)[:, None, None] * n + idx[None], (2, 0, 1))  # (B, 3, F)
    dof_s, dof_r = dof[:, :, :f0].reshape(batch, -1), dof[:, :, f0:].reshape(batch, -1)
    p0 = body.precond
    g_sr = p0[dof_s[:, :, None], dof_r[:, None, :]].reshape(batch, 3, f0, 3, k)
    g_rr = p0[dof_r[:, :, None], dof_r[:, None, :]].reshape(batch, 3, k, 3, k)
    g_rs = jnp.transpose(g_sr, (0, 3, 4, 1, 2))  # P0 is symmetric
    g_ss = jnp.broadcast_to(g.reshape(-1, 3, f0, 3, f0), (batch, 3, f0, 3, f0))
    g = jnp.concatenate([jnp.concatenate([g_ss, g_sr], 4), jnp.concatenate([g_rs, g_rr], 4)],
                        2)
    # batch-leading, whole rows of the symmetric P0: gathered with the copies minor, (3N, 3K,
    # B), XLA CPU transposed them again in every application
    cols = jnp.take(p0, dof_r, axis=0)  # (B, 3K, 3N)
    return g.reshape(batch, 3 * (f0 + k), 3 * (f0 + k)), cols


def _diagonal_blocks(m, s: int):
    """The diagonal (s × s) blocks of batch-leading matrices (B, n, n) → (B, n/s, s, s)."""
    q = m.shape[-1] // s
    i = jnp.arange(q)
    return jnp.moveaxis(m.reshape(m.shape[0], q, s, q, s)[:, i, :, i, :], 0, 1)


#: Blocks up to this size are multiplied as sums of elementwise products in
#: :func:`lower_inverse`: XLA CPU's batched dot ran the (B, 8, 6, 6) products of the 72-row
#: slot matrix at 0.5 GFLOP/s (7.6 µs per copy-step at 1,024 copies); the larger ones it runs
#: at 10–40 GFLOP/s as dots.
_ELEMENTWISE_MAX = 6


def _block_mm(a, b):
    """``a @ b`` of batch-leading (…, m, k) and (…, k, n) blocks: a dot, or for blocks up to
    :data:`_ELEMENTWISE_MAX` a sum of k elementwise products."""
    if max(a.shape[-2:]) > _ELEMENTWISE_MAX or b.shape[-1] > _ELEMENTWISE_MAX:
        return a @ b
    return sum(a[..., :, k, None] * b[..., None, k, :] for k in range(a.shape[-1]))


def _merge(xa, xd, c):
    """The inverse of ``[[A, 0], [C, D]]`` from A⁻¹ (…, a, a), D⁻¹ (…, d, d) and C (…, d, a):
    ``[[A⁻¹, 0], [−D⁻¹ C A⁻¹, D⁻¹]]``."""
    zero = jnp.zeros(xa.shape[:-1] + xd.shape[-1:], xa.dtype)
    return jnp.concatenate([jnp.concatenate([xa, zero], -1),
                            jnp.concatenate([-_block_mm(xd, _block_mm(c, xa)), xd], -1)], -2)


def cholesky_lower_inverse(w):
    """``L⁻¹`` for the lower Cholesky factor L of each symmetric positive definite ``w``
    (…, n, n), n a multiple of 3, from its lower triangle."""
    flat = w.reshape((-1,) + w.shape[-2:])
    return lower_inverse(jax.lax.linalg.cholesky(flat, symmetrize_input=False)).reshape(
        w.shape)


def lower_inverse(low):
    """Inverses of batch-leading lower-triangular matrices (B, n, n), n a multiple of 3.

    Bottom-up: the 3 × 3 diagonal blocks are inverted in closed form, then neighbouring pairs
    of equal diagonal blocks are merged with ``[[A, 0], [C, D]]⁻¹ = [[A⁻¹, 0], [−D⁻¹ C A⁻¹,
    D⁻¹]]``, all pairs of a level in one batched product (an odd block out waits), until the
    blocks left have the sizes of n/3's binary digits (72 rows: 48 and 24), which are merged
    in turn. This replaces LAPACK's ``trsm`` against an identity, which took ~190 µs per
    copy-step and factorisation inside the robot's step on XLA CPU (jaxlib 0.10.2; 30–40 µs
    alone), and in a later try the step with it never finished (``experiments/README.md``).
    (Padding n to 3·2ᵏ instead did 2.4× the work at n = 72.)"""
    b, n = low.shape[0], low.shape[-1]
    if n % 3:
        raise ValueError(f"matrix size {n} is not a multiple of 3")
    d = _diagonal_blocks(low, 3)  # (B, q, 3, 3): [[a, 0, 0], [b, c, 0], [d, e, f]]
    ia, ic, i_f = 1.0 / d[..., 0, 0], 1.0 / d[..., 1, 1], 1.0 / d[..., 2, 2]
    z = jnp.zeros_like(ia)
    x = jnp.stack([jnp.stack([ia, z, z], -1),
                   jnp.stack([-d[..., 1, 0] * ia * ic, ic, z], -1),
                   jnp.stack([(d[..., 1, 0] * d[..., 2, 1] - d[..., 1, 1] * d[..., 2, 0])
                              * ia * ic * i_f, -d[..., 2, 1] * ic * i_f, i_f], -1)], -2)
    groups = [(0, x)]  # (row offset, inverses (B, count, s, s) of consecutive s-blocks)
    while any(g.shape[1] > 1 for _, g in groups):
        level = []
        for off, g in groups:
            cnt, s = g.shape[1], g.shape[-1]
            if cnt == 1:
                level.append((off, g))
                continue
            c2 = cnt // 2
            sub = low[:, off:off + 2 * c2 * s, off:off + 2 * c2 * s]
            i = jnp.arange(c2)
            c = jnp.moveaxis(sub.reshape(b, c2, 2, s, c2, 2, s)[:, i, 1, :, i, 0, :], 0, 1)
            level.append((off, _merge(g[:, 0:2 * c2:2], g[:, 1:2 * c2:2], c)))
            if cnt % 2:
                level.append((off + 2 * c2 * s, g[:, -1:]))
        groups = level
    x = groups[0][1][:, 0]
    for off, g in groups[1:]:
        x = _merge(x, g[:, 0], low[:, off:off + g.shape[-1], :off])
    return x


@jax.named_scope("node_frames")
def node_rotations(body, Q):
    """Per-node frames (3, 3, N, B) for the preconditioner: the volume-weighted mean of the
    adjacent element rotations. Not re-orthonormalised: ``R P0 Rᵀ`` stays symmetric positive
    definite for any non-singular R, and for smooth motion the mean is within O(strain) of a
    rotation, so the extra polar iterations bought no CG iterations."""
    return _node_frames(Q, body.tets, body.vol / 4.0, body.node_vol_inv)


def _node_frames(Q, tets, w, nvi):
    """``nvi_n Σ_{e∋n} w_e Q_e``: (3, 3, E, B), (E, 4), (E,), (N,) → (3, 3, N, B)."""
    n = nvi.shape[0]
    flat = (Q * w[:, None]).reshape(9, Q.shape[2], Q.shape[3])  # (9, E, B)
    s = el.segment_sum_planes(jnp.tile(flat, (1, 4, 1)), tets.T.reshape(-1), n)
    return s.reshape(3, 3, n, Q.shape[-1]) * nvi[:, None]


def large_rotations_and_frames(x, tets, rest_frame, w, nvi):
    """The element rotations of ``SimConfig(rotation="large")`` (3, 3, E, B) and their node
    frames (3, 3, N, B) (:func:`node_rotations` with ``w = V_e / 4``, ``nvi`` its
    node sums' inverses) of positions x (3, N, B): the XLA form of the fused C++ pass
    (:func:`tripod.fem.fused.rotations_and_frames`)."""
    Q = el.rotations(None, el.gather_elements(x, tets), rest_frame, "large")
    with jax.named_scope("node_frames"):
        return Q, _node_frames(Q, tets, w, nvi)
