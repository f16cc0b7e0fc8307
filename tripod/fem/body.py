"""A simulated soft body: everything about a mesh that does not change while it moves.

:func:`make_body` turns a host :class:`~tripod.fem.mesh.Mesh` into a :class:`Body` pytree of
constant device arrays (shape-function gradients, volumes, mass fractions, fixed-node mask, cable
embedding, shared stiffness operators, the preconditioner) plus static metadata (names, counts,
:class:`~tripod.fem.types.SimConfig`). Differentiable physical parameters live apart, in
:class:`~tripod.fem.types.Params`.

Shared operators. The rest stiffness is linear in the Lamé parameters,
``K0 = λ K_λ + μ K_μ`` with two constant sparse matrices (3N × 3N, node-major dofs), so a
per-copy (λ, μ) costs nothing extra. The dense preconditioner is the exact inverse of the rest
system matrix ``A0 = (1 + hα) M + h (h + β) K0`` at the *nominal* parameters given to
:func:`make_body`, rows and columns of fixed nodes replaced by the identity. Because node masses
are scalars, ``R A0 Rᵀ`` with per-node rotations R has inverse ``R A0⁻¹ Rᵀ``: exact for the warped
tangent at nominal parameters, and a close preconditioner otherwise.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from flax import struct
from jax.experimental import sparse as jsparse

from tripod.fem import cables as cab
from tripod.fem import elements as el
from tripod.fem.mesh import Mesh, surface_nodes
from tripod.fem.precond import (
    Compressed,
    coarse_space,
    compress,
    nominal_inverse,
    slot_columns,
    two_level_columns,
)
from tripod.fem.types import Params, SimConfig


@struct.dataclass
class Body:
    """Constant data of one simulated body (shared by every copy).

    Attributes:
      rest_x: (N, 3) rest node positions (mm).
      tets: (E, 4) int32 connectivity.
      grad_n: (E, 4, 3) shape-function gradients (1/mm).
      vol: (E,) rest volumes (mm³).
      dm_inv: (E, 3, 3) inverse rest edge matrices (1/mm).
      rest_frame: (3, 3, E) rest Gram–Schmidt frames (rows first).
      mass_w: (N,) fraction of the total mass carried by each node (sums to 1).
      node_vol_inv: (N,) 1 / (volume attributed to each node, Σ_e∋n V_e / 4) (1/mm³).
      free: (3, N) 1.0 for free degrees of freedom, 0.0 for fixed ones (component-major).
      k_lam, k_mu: (3N, 3N) sparse BCSR rest-stiffness parts (mm), component-major dofs.
      precond: (3N, 3N) dense inverse of the nominal rest matrix (1/kg), or (3, 3, N) block
        inverses.
      precond_blocks: the dense ``precond`` as node-cluster blocks with low-rank coupling
        (:class:`tripod.fem.precond.Compressed`; empty where the dense product is used).
      precond_coarse: (3N, k) the two-level preconditioner's coarse modes (orthonormal
        eigenvectors of the nominal rest matrix, component-major dofs; see
        :func:`tripod.fem.precond.coarse_space`) and precond_coarse_inv: (k,) their inverse
        eigenvalues (1/kg); k = 0 without a coarse space.
      cable_nodes: (C, P, K) int32; cable_w: (C, P, K) embedding weights; cable_seg: (C, P−1);
        cable_rest: (C,) rest lengths (mm).
      contact_mask: (N,) 1.0 for free nodes that can touch the floor (by default the surface
        nodes), 0.0 elsewhere.
      contact_patch: (P, N) 1.0 where a contact node belongs to friction patch p (each contact
        node in exactly one); (0, N) for per-node friction. Used by the ``projected`` friction
        model (see :class:`tripod.fem.contact.Floor`).
      cable_block_nodes: (C, n_b) int32 the nodes each cable touches (its embedding nodes,
        padded by repeating the first); cable_block_local: (C, P, K) int32 each cable point's
        embedding nodes as indices into its row of ``cable_block_nodes``;
        precond_cable_blocks: (C, 3N, 3·n_b) the dense preconditioner's columns at each
        cable's dofs (column a·n_b + j: component a of node ``cable_block_nodes[c, j]``; zero
        for padding), so P Jᵀ costs one (3N × 3·n_b) product per cable (n_b ≈ 31 nodes on
        the coarse tripod, against 207 for the union of the nine). Empty without a dense
        preconditioner.
      slot_nodes: (S,) int32 sorted nodes among which the contact slots are chosen (see
        ``make_body(contact_slot_nodes=...)``); precond_slot_cols: (3N, 3S) the columns of the
        dense preconditioner at their dofs (component-major: column c·S + j is component c of
        node ``slot_nodes[j]``); precond_slot_block: (3S, 3S) its rows at the same dofs,
        the block between the candidates in the same component-major order, from which the
        slot matrix is built. All empty without slots.
      roam_nodes: (E,) int32 the contact nodes off ``slot_nodes``, among which the
        ``contact_roaming_slots`` are chosen (empty without them).
      config: static :class:`SimConfig`.
      node_set_names, cable_names: static names; node_sets: static dict name → tuple(indices).
      dense_precond: static, whether ``precond`` is dense.
    """

    rest_x: jnp.ndarray
    tets: jnp.ndarray
    grad_n: jnp.ndarray
    vol: jnp.ndarray
    dm_inv: jnp.ndarray
    rest_frame: jnp.ndarray
    mass_w: jnp.ndarray
    node_vol_inv: jnp.ndarray
    free: jnp.ndarray
    k_lam: jsparse.BCSR
    k_mu: jsparse.BCSR
    precond: jnp.ndarray
    precond_blocks: Compressed
    precond_coarse: jnp.ndarray
    precond_coarse_inv: jnp.ndarray
    cable_nodes: jnp.ndarray
    cable_w: jnp.ndarray
    cable_seg: jnp.ndarray
    cable_rest: jnp.ndarray
    cable_block_nodes: jnp.ndarray
    cable_block_local: jnp.ndarray
    precond_cable_blocks: jnp.ndarray
    contact_mask: jnp.ndarray
    contact_patch: jnp.ndarray
    slot_nodes: jnp.ndarray
    precond_slot_cols: jnp.ndarray
    precond_slot_block: jnp.ndarray
    roam_nodes: jnp.ndarray
    config: SimConfig = struct.field(pytree_node=False)
    cable_names: tuple = struct.field(pytree_node=False, default=())
    node_sets: dict = struct.field(pytree_node=False, default_factory=dict)
    dense_precond: bool = struct.field(pytree_node=False, default=True)
    name: str = struct.field(pytree_node=False, default="body")
    contact_slots: int = struct.field(pytree_node=False, default=0)
    contact_roaming_slots: int = struct.field(pytree_node=False, default=0)
    contact_roaming_share: float = struct.field(pytree_node=False, default=1.0)
    has_fixed: bool = struct.field(pytree_node=False, default=False)

    @property
    def n_nodes(self) -> int:
        return int(self.rest_x.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def n_cables(self) -> int:
        return len(self.cable_names)

    def node_set(self, name: str) -> np.ndarray:
        """Indices of a named node set (host array); clear error for unknown names."""
        try:
            return np.asarray(self.node_sets[name], dtype=np.int32)
        except KeyError:
            raise KeyError(f"unknown node set {name!r}; this body has {sorted(self.node_sets)}"
                           ) from None

    def cable_index(self, name: str) -> int:
        try:
            return self.cable_names.index(name)
        except ValueError:
            raise KeyError(f"unknown cable {name!r}; this body has {list(self.cable_names)}"
                           ) from None


def stiffness_parts(nodes: np.ndarray, tets: np.ndarray, grad_n: np.ndarray, vol: np.ndarray):
    """Assemble ``K_λ`` and ``K_μ`` (scipy CSR, 3N × 3N) with ``K0 = λ K_λ + μ K_μ``.

    Dofs are component-major (dof ``c·N + n``), matching the (3, N, B) node-field layout.

    ``K_λ[ia, jb] = V ∂_a N_i ∂_b N_j``; ``K_μ[ia, jb] = V (δ_ab ∇N_i·∇N_j + ∂_b N_i ∂_a N_j)``.
    """
    n = len(nodes)
    g = grad_n  # (E, 4, 3)
    kl = np.einsum("e,eia,ejb->eiajb", vol, g, g)
    dot = np.einsum("eik,ejk->eij", g, g)
    km = np.einsum("e,eij,ab->eiajb", vol, dot, np.eye(3)) + np.einsum(
        "e,eib,eja->eiajb", vol, g, g)
    dof = (tets[:, :, None] + n * np.arange(3)[None, None, :]).reshape(len(tets), 12)
    rows = np.repeat(dof[:, :, None], 12, axis=2).ravel()
    cols = np.repeat(dof[:, None, :], 12, axis=1).ravel()
    shape = (3 * n, 3 * n)
    kl = sp.coo_matrix((kl.reshape(len(tets), 12, 12).ravel(), (rows, cols)), shape).tocsr()
    km = sp.coo_matrix((km.reshape(len(tets), 12, 12).ravel(), (rows, cols)), shape).tocsr()
    return kl, km


def _resolve_fixed(mesh: Mesh, fixed) -> np.ndarray:
    if fixed is None:
        return np.zeros(0, dtype=np.int64)
    if isinstance(fixed, str):
        return mesh.node_set(fixed)
    if isinstance(fixed, dict):  # {"box": (lo, hi)}
        if set(fixed) != {"box"}:
            raise ValueError(f"fixed must be a node-set name, list of names, index array or "
                             f"{{'box': (lo, hi)}}, got keys {sorted(fixed)}")
        idx = mesh.nodes_in_box(*fixed["box"])
        if idx.size == 0:
            raise ValueError(f"fixed box {fixed['box']} contains no nodes")
        return idx
    if isinstance(fixed, Sequence) and fixed and all(isinstance(f, str) for f in fixed):
        return np.unique(np.concatenate([mesh.node_set(f) for f in fixed]))
    idx = np.unique(np.asarray(fixed, dtype=np.int64))
    if idx.size and (idx.min() < 0 or idx.max() >= mesh.n_nodes):
        raise ValueError(f"fixed node indices must lie in 0..{mesh.n_nodes - 1}")
    return idx


def make_body(mesh: Mesh, *, fixed=None, fixed_axes=None, cables: Sequence[str] | None = None,
              config: SimConfig | None = None, params: Params | None = None,
              anchor_radius: float = 0.0, contact_nodes="surface", contact_slots: int = 0,
              contact_slot_nodes=None, contact_roaming_slots: int = 0,
              contact_roaming_share: float = 1.0, contact_patches="body",
              cable_max_outside: float = 5.0, dtype=None) -> Body:
    """Build a :class:`Body` from a mesh.

    Args:
      mesh: validated mesh (see :mod:`tripod.fem.mesh`).
      fixed: nodes held where the initial state puts them (Dirichlet, all three components): a
        node-set name, a list of names, an index array, or ``{"box": (lo, hi)}`` (mm).
      fixed_axes: per-component constraints (rollers), a list of ``(nodes, axes)`` pairs with
        ``nodes`` in any form ``fixed`` takes and ``axes`` a string such as ``"x"`` or ``"yz"``.
      cables: names of ``mesh.cables`` to simulate, in action order (default: all, sorted).
      config: static solver configuration (default :class:`SimConfig`).
      params: nominal parameters for the preconditioner (default: the study's).
      anchor_radius: radius (mm) of the disc each cable end is attached to; 0 attaches the end
        to one tetrahedron, as SOFA does (see :func:`tripod.fem.cables.pack_cables`).
      contact_nodes: nodes that can touch the floor (used when ``config.floor`` is set):
        ``"surface"`` (all boundary nodes, default) or any form ``fixed`` takes. Fixed nodes
        never take part.
      contact_slots: how many contacting nodes per copy (at most) the shared preconditioner
        (dense or two-level; not node blocks alone) is made exact for, by a Woodbury
        correction of size 3·F per copy (F = ``contact_slots``, chosen every step among the
        active contacts on ``contact_slot_nodes``). Contacts beyond
        F, or off those nodes, are still exact constraints but CG converges slowly on them, and
        with a few iterations the contact forces come out wrong: size F for the contacts you
        expect (the standing robot has 24; 24 slots changed the walking results, 32 did not).
        0: no correction.
      contact_slot_nodes: the nodes the slots are chosen among (any form ``fixed`` takes;
        default: every contact node). Each application of the correction is one product with
        the preconditioner's columns at these nodes, (3N × 3S) per copy, so a small set where
        contacts happen (the robot's feet) makes it several times cheaper than the full (3N)²
        product; contacts elsewhere are still exact constraints, but without the correction.
      contact_roaming_slots: K more slots per copy, chosen every step among the contact nodes
        off ``contact_slot_nodes``: the K carrying the stiffest contact (smooth contact: the
        trace of D; projected: any active one). Their preconditioner columns are gathered
        per copy once per step, (3K × 3N), so the robot's feet keep the cheap shared columns
        and a robot lying on its platform or a leg's side still gets exact contacts there
        (without them, 4 CG iterations left such contacts unresolved and a flipped robot
        under random commands sank through the floor and inverted elements). Dense
        preconditioner only.
      contact_roaming_share: smooth contact, batches of at least
        :data:`tripod.fem.precond.ROAMING_SUBSET_MIN_BATCH` copies: the roaming slots are
        built for the ``ceil(share · B)`` copies with the stiffest contacts off
        ``contact_slot_nodes``, the others get the static slots alone (exact for them: a
        copy with no such contact has nothing for a roaming slot to correct). A step in which
        more copies than that touch off the set gives every copy the roaming slots (the
        result is the same; only the cost differs). 1 (default): every copy, every step.
      contact_patches: friction patches of the ``projected`` friction model (each patch sticks
        or slides as a whole, on the cone of its summed normal force, like a foot):
        ``"body"`` (default: one patch), ``"node"`` (every contact node on its own), or a list
        of node sets in any form ``fixed`` takes (first match wins; contact nodes in none form
        one more patch).
      dtype: float dtype (default: JAX's default, float64 with x64 enabled).
    """
    config = config or SimConfig()
    params = (params or Params.create()).validate()
    dtype = dtype or jnp.zeros(()).dtype
    nodes, tets = mesh.nodes, mesh.tets.astype(np.int64)
    n = mesh.n_nodes
    grad_n, vol, dm_inv = el.shape_gradients(nodes, tets)
    x = nodes[tets]
    frame = _gs_frame_np(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    node_vol = np.zeros(n)
    np.add.at(node_vol, tets.ravel(), np.repeat(vol / 4.0, 4))
    if config.mass_mode == "uniform":
        mass_w = np.full(n, 1.0 / n)
    else:
        mass_w = np.zeros(n)
        np.add.at(mass_w, tets.ravel(), np.repeat(vol / 4.0, 4))
        mass_w /= mass_w.sum()
    free3 = _free_dofs(mesh, fixed, fixed_axes)
    contact = np.zeros(n)
    if isinstance(contact_nodes, str) and contact_nodes == "surface":
        contact[surface_nodes(tets)] = 1.0
    else:
        contact[_resolve_fixed(mesh, contact_nodes)] = 1.0
    contact *= free3.min(axis=0)
    patch = _contact_patches(mesh, contact, contact_patches)
    names = tuple(sorted(mesh.cables) if cables is None else cables)
    for c in names:
        if c not in mesh.cables:
            raise KeyError(f"unknown cable {c!r}; this mesh has {sorted(mesh.cables)}")
    packed = cab.pack_cables(nodes, tets, {c: mesh.cables[c] for c in names},
                             anchor_radius=anchor_radius, max_outside=cable_max_outside)
    kl, km = stiffness_parts(nodes, tets, grad_n, vol)

    # Nominal rest system matrix and its (dense or block) inverse.
    lam, mu = el.lame(float(params.E), float(params.nu))
    use_dense = config.dense_for(3 * n)
    k0 = (lam * kl + mu * km).tocsr()
    precond = nominal_inverse(k0, mass_w * float(params.mass), free3, config.dt,
                              float(params.alpha), float(params.beta), use_dense)
    blocks = None
    if use_dense:
        precond, blocks = compress(precond, nodes, config.precond_compression)
    if config.coarse_for(3 * n):
        coarse, coarse_inv = coarse_space(k0, mass_w * float(params.mass), free3, config.dt,
                                          float(params.alpha), float(params.beta),
                                          config.coarse_modes)
    else:
        coarse, coarse_inv = np.zeros((3 * n, 0)), np.zeros(0)
    # the shared preconditioner's columns, for the contact slots (none with node blocks alone)
    columns = (functools.partial(_dense_columns, precond) if use_dense
               else functools.partial(two_level_columns, precond, coarse, coarse_inv)
               if coarse.shape[1] else None)

    block_nodes, block_local, cable_blocks = _cable_blocks(
        packed["nodes"], packed["weights"], precond if use_dense else None)
    contact_slots, slot_nodes, slot_cols, slot_block = _slot_data(
        mesh, contact, contact_slots, contact_slot_nodes, columns)
    if contact_roaming_slots < 0:
        raise ValueError(f"contact_roaming_slots must be >= 0, got {contact_roaming_slots}")
    if contact_roaming_slots and not contact_slots:
        raise ValueError("contact_roaming_slots needs contact_slots (the static slot set)")
    if contact_roaming_slots and not use_dense:
        raise ValueError("contact_roaming_slots needs the dense preconditioner (their columns "
                         "are gathered from it per copy)")
    if not 0.0 < contact_roaming_share <= 1.0:
        raise ValueError(f"contact_roaming_share must be in (0, 1], got {contact_roaming_share}")
    if contact_roaming_share < 1.0 and not (config.floor is not None and config.floor.smooth):
        raise ValueError("contact_roaming_share < 1 needs the smooth contact "
                         "(Floor(friction_model='smooth'))")
    roam_nodes = np.setdiff1d(np.flatnonzero(contact > 0), slot_nodes)
    contact_roaming_slots = int(min(contact_roaming_slots, len(roam_nodes)))
    if not contact_roaming_slots:
        roam_nodes = np.zeros(0, np.int64)

    def arr(a):
        return jnp.asarray(a, dtype=dtype)

    def bcsr(m):
        m = m.astype(np.dtype(dtype)).tocsr()
        m.sort_indices()
        return jsparse.BCSR.from_scipy_sparse(m)

    node_sets = {k: tuple(int(i) for i in v) for k, v in mesh.node_sets.items()}
    return Body(
        rest_x=arr(nodes), tets=jnp.asarray(tets, jnp.int32), grad_n=arr(grad_n), vol=arr(vol),
        dm_inv=arr(dm_inv), rest_frame=arr(frame.transpose(1, 2, 0)), mass_w=arr(mass_w),
        node_vol_inv=arr(1.0 / node_vol),
        free=arr(free3),
        k_lam=bcsr(kl), k_mu=bcsr(km), precond=arr(precond),
        precond_blocks=Compressed.cast(blocks, dtype),
        precond_coarse=arr(coarse), precond_coarse_inv=arr(coarse_inv),
        cable_nodes=jnp.asarray(packed["nodes"], jnp.int32), cable_w=arr(packed["weights"]),
        cable_seg=arr(packed["seg_mask"]), cable_rest=arr(packed["rest_length"]),
        cable_block_nodes=jnp.asarray(block_nodes, jnp.int32),
        cable_block_local=jnp.asarray(block_local, jnp.int32),
        precond_cable_blocks=arr(cable_blocks),
        contact_mask=arr(contact), contact_patch=arr(patch), contact_slots=contact_slots,
        slot_nodes=jnp.asarray(slot_nodes, jnp.int32), precond_slot_cols=arr(slot_cols),
        precond_slot_block=arr(slot_block), roam_nodes=jnp.asarray(roam_nodes, jnp.int32),
        contact_roaming_slots=contact_roaming_slots,
        contact_roaming_share=float(contact_roaming_share),
        has_fixed=bool((free3 < 1).any()),
        config=config, cable_names=names, node_sets=node_sets, dense_precond=use_dense,
        name=mesh.name)


def _free_dofs(mesh: Mesh, fixed, fixed_axes) -> np.ndarray:
    """(3, N) 1 on free dofs, 0 on those fixed by ``fixed`` (all components) and
    ``fixed_axes`` (per axis); see :func:`make_body`."""
    free3 = np.ones((3, mesh.n_nodes))
    free3[:, _resolve_fixed(mesh, fixed)] = 0.0
    for spec, axes in fixed_axes or ():
        if not axes or set(axes) - set("xyz"):
            raise ValueError(f"fixed_axes axes must be letters from 'xyz', got {axes!r}")
        idx = _resolve_fixed(mesh, spec)
        for a in axes:
            free3["xyz".index(a), idx] = 0.0
    return free3


def _dense_columns(precond, dofs):
    return precond[:, dofs]


def _slot_data(mesh: Mesh, contact, contact_slots: int, contact_slot_nodes, columns):
    """The Woodbury slot layout of :func:`make_body`: ``(F, slot nodes (S,), the shared
    preconditioner's columns at them (3N, 3S), its block between them (3S, 3S))``;
    ``columns(dofs)`` gives the preconditioner's columns, None for node blocks alone (no
    slots possible)."""
    n = mesh.n_nodes
    if contact_slots and columns is None:
        raise ValueError("contact_slots needs the dense or two-level preconditioner")
    if contact_slots < 0:
        raise ValueError(f"contact_slots must be >= 0, got {contact_slots}")
    if contact_slot_nodes is None:
        slot_nodes = np.flatnonzero(contact > 0)
    else:
        slot_nodes = _resolve_fixed(mesh, contact_slot_nodes)
        slot_nodes = slot_nodes[contact[slot_nodes] > 0]
        if contact_slots and not len(slot_nodes):
            raise ValueError("contact_slot_nodes holds no contact node (free surface node "
                             "or contact_nodes member)")
    contact_slots = int(min(contact_slots, len(slot_nodes)))
    if not contact_slots:
        return 0, np.zeros(0, np.int64), np.zeros((3 * n, 0)), np.zeros((0, 0))
    return (contact_slots, slot_nodes) + slot_columns(columns, n, slot_nodes)


def _cable_blocks(cnodes, weights, precond):
    """Per-cable node lists, local point indices and preconditioner columns (see ``Body``)."""
    n_c = cnodes.shape[0]
    if not n_c:
        return np.zeros((0, 0), np.int64), cnodes, np.zeros((0, 0, 0))
    sets = [np.unique(cnodes[c][weights[c] != 0]) for c in range(n_c)]
    n_b = max(len(s) for s in sets)
    nodes = np.stack([np.pad(s, (0, n_b - len(s)), constant_values=s[0]) for s in sets])
    local = np.zeros(cnodes.shape, np.int64)  # weight-0 padding points at local node 0
    for c, s in enumerate(sets):
        hit = weights[c] != 0
        local[c][hit] = np.searchsorted(s, cnodes[c][hit])
    if precond is None:
        return nodes, local, np.zeros((0, 0, 0))
    n = precond.shape[0] // 3
    real = np.stack([np.arange(n_b) < len(s) for s in sets])  # (C, n_b)
    dofs = nodes[:, None, :] + n * np.arange(3)[None, :, None]  # (C, 3, n_b)
    cols = precond[:, dofs.reshape(n_c, -1)]  # (3N, C, 3·n_b)
    cols = cols * np.tile(real, (1, 3))[None]
    return nodes, local, cols.transpose(1, 0, 2)


def _contact_patches(mesh: Mesh, contact: np.ndarray, spec) -> np.ndarray:
    """(P, N) one-hot friction-patch membership of the contact nodes (see ``make_body``)."""
    n = len(contact)
    on = contact > 0
    if isinstance(spec, str):
        if spec == "body":
            return on[None, :].astype(float)
        if spec == "node":
            return np.zeros((0, n))
        raise ValueError(f"contact_patches must be 'body', 'node' or a list of node sets, "
                         f"got {spec!r}")
    owner = np.full(n, -1)
    for p, s in enumerate(spec):
        idx = _resolve_fixed(mesh, s)
        take = idx[owner[idx] < 0]
        owner[take] = p
    n_named = len(spec)
    owner[(owner < 0) & on] = n_named
    n_patch = n_named + int(((owner == n_named) & on).any())
    out = np.zeros((n_patch, n))
    sel = on & (owner >= 0)
    out[owner[sel], np.flatnonzero(sel)] = 1.0
    empty = [i for i in range(n_named) if out[i].sum() == 0]
    if empty:
        raise ValueError(f"contact_patches {[spec[i] for i in empty]} contain no contact node")
    return out


def _gs_frame_np(e1, e2):
    ex = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    ez = np.cross(ex, e2)
    ez /= np.linalg.norm(ez, axis=1, keepdims=True)
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez], axis=1)
