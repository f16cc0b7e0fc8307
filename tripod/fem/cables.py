"""Cables: polylines embedded in the mesh, their lengths and length Jacobians.

Each cable point is attached to one tetrahedron with barycentric weights: the containing one, or
(for points on or just outside the surface) the nearest one with extrapolated weights, as SOFA's
barycentric mapping does. The cable length is the sum of its segment lengths,
``L = Σ_k |p_{k+1} − p_k|``, so a tension T acts at every point along the unit tangents
(eyelet forces at interior points, pulls at the two ends). Cables of different point counts are
padded to a common count ``P`` with zero-length segments masked out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem import fused
from tripod.fem.elements import segment_sum_planes


def embed_points(nodes: np.ndarray, tets: np.ndarray, points: np.ndarray, tol: float = 1e-9):
    """Barycentric embedding of points (host, NumPy).

    Args:
      nodes: (N, 3) mesh nodes (mm); tets: (E, 4) connectivity; points: (M, 3) points (mm).

    Returns:
      ``(tet_index (M,), node_index (M, 4), weights (M, 4), outside_distance (M,))``: the
      element whose smallest barycentric coordinate is largest (the containing one when there is
      one); the outside distance (mm) is 0 inside, else the distance from the point to that
      element (weights then extrapolate, as SOFA's barycentric mapping does).
    """
    x = nodes[tets]  # (E, 4, 3)
    t_mat = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    t_inv = np.linalg.inv(t_mat)
    rel = points[:, None, :] - x[None, :, 0, :]  # (M, E, 3)
    lam123 = np.einsum("eij,mej->mei", t_inv, rel)
    lam = np.concatenate([1.0 - lam123.sum(-1, keepdims=True), lam123], axis=-1)  # (M, E, 4)
    worst = lam.min(axis=-1)  # ≥ 0 inside
    best = worst.argmax(axis=1)
    w = lam[np.arange(len(points)), best]
    # distance outside: reconstruct point from clipped weights
    wc = np.clip(w, 0, None)
    wc = wc / wc.sum(axis=1, keepdims=True)
    proj = np.einsum("mi,mij->mj", wc, x[best])
    dist = np.where(worst[np.arange(len(points)), best] >= -tol, 0.0,
                    np.linalg.norm(proj - points, axis=1))
    return best, tets[best], w, dist


def polyline_length(pts: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def _anchor_samples(centre, axis, radius, rings=2, per_ring=8):
    """Points on a disc of ``radius`` around ``centre``, normal to ``axis`` (centre included)."""
    axis = axis / np.linalg.norm(axis)
    a = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    pts = [centre]
    for k in range(1, rings + 1):
        r = radius * k / rings
        for j in range(per_ring * k):
            t = 2 * np.pi * j / (per_ring * k)
            pts.append(centre + r * (np.cos(t) * e1 + np.sin(t) * e2))
    return np.array(pts)


def _embed_anchor(nodes, tets, centre, axis, radius):
    """Node weights of an anchor disc.

    The disc's sample points that lie inside the mesh are averaged with the weights closest to
    uniform (least squares) whose weighted mean is exactly the cable's end point, so the anchor's
    rest position is the end point while its load spreads over the disc.
    """
    pts = _anchor_samples(centre, axis, radius)
    _, nn, w, d = embed_points(nodes, tets, pts)
    keep = d == 0
    keep[0] = True
    p = pts[keep]
    u = np.full(len(p), 1.0 / len(p))
    a = np.vstack([p.T, np.ones(len(p))])  # (4, S)
    b = np.append(centre, 1.0)
    sw = u + a.T @ np.linalg.lstsq(a @ a.T, b - a @ u, rcond=None)[0]
    ids, inv = np.unique(nn[keep].ravel(), return_inverse=True)
    wts = np.zeros(len(ids))
    np.add.at(wts, inv, (w[keep] * sw[:, None]).ravel())
    return ids, wts


def pack_cables(nodes, tets, cables: dict[str, np.ndarray], max_outside: float = 5.0,
                anchor_radius: float = 0.0):
    """Embed named polylines and pad them to common point and node counts.

    Interior (eyelet) points are barycentric in one tetrahedron, as SOFA. With
    ``anchor_radius > 0`` the two end points are attached to an anchor disc of that radius
    (normal to the end segment), i.e. the mean position of points spread over the disc, instead
    of a single element: a point load on one small tetrahedron makes the end sink into the
    material by an amount that grows as the mesh is refined.

    Returns:
      dict with ``nodes`` (C, P, K) int32, ``weights`` (C, P, K), ``seg_mask`` (C, P−1),
      ``rest_length`` (C,) (mm), ``names`` (tuple) and ``outside`` (C, P) distances (mm).

    Raises:
      ValueError: a point lies more than ``max_outside`` mm outside the mesh.
    """
    names = tuple(cables)
    if not names:
        return dict(names=(), nodes=np.zeros((0, 2, 4), np.int32), weights=np.zeros((0, 2, 4)),
                    seg_mask=np.zeros((0, 1)), rest_length=np.zeros((0,)),
                    outside=np.zeros((0, 2)))
    p_max = max(len(v) for v in cables.values())
    per_point = {}
    out = np.zeros((len(names), p_max))
    for k, name in enumerate(names):
        pts = np.asarray(cables[name], dtype=np.float64)
        _, nn, w, d = embed_points(nodes, tets, pts)
        if np.any(d > max_outside):
            raise ValueError(f"cable {name!r}: point(s) {np.flatnonzero(d > max_outside).tolist()} "
                             f"lie up to {d.max():.1f} mm outside the mesh")
        rows = [(nn[i], w[i]) for i in range(len(pts))]
        if anchor_radius > 0:
            for i, j in ((0, 1), (len(pts) - 1, len(pts) - 2)):
                rows[i] = _embed_anchor(nodes, tets, pts[i], pts[j] - pts[i], anchor_radius)
        # pad by repeating the last point: zero-length segments, masked
        rows += [rows[-1]] * (p_max - len(pts))
        per_point[name] = rows
        out[k, : len(pts)] = d
    k_max = max(len(r[0]) for rows in per_point.values() for r in rows)
    c = len(names)
    nid = np.zeros((c, p_max, k_max), np.int32)
    wts = np.zeros((c, p_max, k_max))
    seg = np.zeros((c, p_max - 1))
    rest = np.zeros(c)
    for k, name in enumerate(names):
        for i, (ids, w) in enumerate(per_point[name]):
            nid[k, i, : len(ids)], wts[k, i, : len(ids)] = ids, w
            nid[k, i, len(ids):] = ids[0]  # zero weights
        n = len(cables[name])
        seg[k, : n - 1] = 1.0
        p = np.einsum("pk,pkj->pj", wts[k, :n], nodes[nid[k, :n]])
        rest[k] = polyline_length(p)
    return dict(names=names, nodes=nid, weights=wts, seg_mask=seg, rest_length=rest, outside=out)


def cable_points(x, cnodes, cweights):
    """Current cable points: x (3, N, B), nodes/weights (C, P, K) → (3, C, P, B)."""
    # unrolled over the K embedding nodes (see :mod:`tripod.fem.xla`)
    return sum(x[:, cnodes[:, :, k]] * cweights[None, :, :, k, None]
               for k in range(cnodes.shape[2]))


@jax.named_scope("cable_geometry")
def lengths_and_tangents(x, cnodes, cweights, seg_mask):
    """Cable lengths (C, B) and point gradients ∂L/∂p (3, C, P, B) at x (3, N, B)."""
    p = cable_points(x, cnodes, cweights)
    d = p[:, :, 1:] - p[:, :, :-1]  # (3, C, P-1, B)
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    ok = sq > 0
    n = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    t = jnp.where(ok, d / jnp.where(ok, n, 1.0), 0.0) * seg_mask[None, :, :, None]
    length = jnp.sum(n * seg_mask[:, :, None], axis=1)
    zero = jnp.zeros_like(t[:, :, :1])
    grad = jnp.concatenate([zero, t], axis=2) - jnp.concatenate([t, zero], axis=2)
    return length, grad


@jax.named_scope("cable_geometry")
def segment_frames(x, cnodes, cweights, seg_mask):
    """Unit segment tangents (3, C, P−1, B) and inverse lengths (C, P−1, B) at x (3, N, B);
    masked (padding) segments get zeros."""
    p = cable_points(x, cnodes, cweights)
    d = p[:, :, 1:] - p[:, :, :-1]
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    ok = (sq > 0) & (seg_mask[:, :, None] > 0)
    inv_len = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return d * inv_len, inv_len


def hessian_apply(segments, cnodes, cweights, weight, v, n_nodes: int, kernel: bool = False):
    """Σ_c weight_c ∂²L_c/∂x² · v — the geometric stiffness of cables under tension.

    Each segment contributes ``(I − t tᵀ)/ℓ`` acting on the difference of its end points' v
    (positive semi-definite for non-negative weights).

    Args:
      segments: ``(t, 1/ℓ)`` from :func:`segment_frames` at the linearisation point.
      weight: (C, B) (e.g. tensions, kg·mm/s²); v: (3, N, B).
      kernel: spread the points onto the nodes in C++ (:func:`tripod.fem.fused.
        scatter_points`; ``SimConfig.element_kernel`` resolved to ``"fused"``).

    Returns:
      (3, N, B) node vectors.
    """
    t, inv_len = segments
    pv = cable_points(v, cnodes, cweights)
    dv = pv[:, :, 1:] - pv[:, :, :-1]
    tdv = t[0] * dv[0] + t[1] * dv[1] + t[2] * dv[2]  # (see :mod:`tripod.fem.xla`)
    proj = (dv - t * tdv[None]) * (inv_len * weight[:, None, :])
    zero = jnp.zeros_like(proj[:, :, :1])
    pf = jnp.concatenate([zero, proj], axis=2) - jnp.concatenate([proj, zero], axis=2)
    return _scatter_points(pf, cnodes, cweights, n_nodes, kernel=kernel)


def _scatter_points(pf, cnodes, cweights, n_nodes: int, ids=None, kernel: bool = False):
    """Spread point vectors (3, C, P, B) to nodes through the embedding weights (with
    ``kernel`` and no ``ids`` in one C++ pass, :func:`tripod.fem.fused.scatter_points`)."""
    if kernel and ids is None:
        return fused.scatter_points(
            lambda pf, cnodes, cweights: _scatter_points(pf, cnodes, cweights, n_nodes),
            pf, cnodes, cweights, n_nodes)
    nf = pf[:, :, :, None, :] * cweights[None, :, :, :, None]  # (3, C, P, K, B)
    flat = nf.reshape(3, -1, nf.shape[-1])
    return segment_sum_planes(flat, cnodes.reshape(-1) if ids is None else ids, n_nodes)


def jac_transpose_columns(grad, cnodes, cweights, scale, n_nodes: int):
    """Columns ``Jᵀ e_i · scale_i`` for every cable at once: (C, B) → (3, N, C, B), one scatter.

    The cable axis sits between nodes and copies so that ``(3N, C·B)`` is a free reshape for the
    shared preconditioner matmul (no transposes in the step).
    """
    n_c = cnodes.shape[0]
    ids = (cnodes * n_c + jnp.arange(n_c)[:, None, None]).reshape(-1)
    out = _scatter_points(grad * scale[None, :, None, :], cnodes, cweights, n_c * n_nodes, ids)
    return out.reshape(3, n_nodes, n_c, -1)


def jac_apply_columns(grad, cnodes, cweights, cols):
    """J applied to every column of (3, N, M, B) → (C, M, B)."""
    # unrolled over the K embedding nodes: the broadcast weights of a (3, C, P, K, M, B)
    # product were materialised by XLA CPU (27 MB at 256 copies)
    pts = sum(cols[:, cnodes[:, :, k]] * cweights[None, :, :, k, None, None]
              for k in range(cnodes.shape[2]))  # (3, C, P, M, B)
    s = sum(grad[c][:, :, None, :] * pts[c] for c in range(3))  # (C, P, M, B)
    return sum(s[:, q] for q in range(s.shape[1]))  # unrolled (see :mod:`tripod.fem.xla`)


def jac_apply(grad, cnodes, cweights, v):
    """J v: (3, C, P, B) point gradients, v (3, N, B) → (C, B)."""
    return jnp.sum(grad * cable_points(v, cnodes, cweights), axis=(0, 2))


def jac_transpose_apply(grad, cnodes, cweights, mu, n_nodes: int, kernel: bool = False):
    """Jᵀ μ: μ (C, B) → node vectors (3, N, B) (``kernel``: as in :func:`hessian_apply`)."""
    return _scatter_points(grad * mu[None, :, None, :], cnodes, cweights, n_nodes,
                           kernel=kernel)
