"""How well the dense preconditioner P0 of a mesh compresses, and how (float64, at rest).

For each scheme, the multiply-adds of its product against the dense one's and the range of
the eigenvalues of ``P0⁻¹ P`` (1 for the exact inverse):

* ``cluster``: k-means node clusters; each cluster's coupling to the rest of the body kept in
  the left singular vectors of its block row above an absolute tolerance (the scheme of
  :func:`tripod.fem.precond.compress`, whose default is 5e-7 ‖P0‖₂);
* ``bisect``: equal clusters by coordinate bisection, one rank for all;
* ``global``: the largest eigenmodes of P0 exactly plus the rest's diagonal blocks.

    python experiments/precond_compression_survey.py --mesh tripod_coarse \
        --out experiments/precond/compression-survey.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np
import scipy.cluster.vq

jax.config.update("jax_enable_x64", True)


def _bisect(x, idx, parts):
    if parts == 1:
        return [idx]
    pts = x[idx]
    order = idx[np.argsort(pts[:, np.argmax(pts.max(0) - pts.min(0))])]
    h = parts // 2
    cut = len(order) * h // parts
    return _bisect(x, order[:cut], h) + _bisect(x, order[cut:], parts - h)


def _cluster_bases(p, dofs, keep):
    """Per cluster its basis: ``keep(singular values)`` → how many left vectors."""
    bases = []
    for i, d in enumerate(dofs):
        rest = np.concatenate([e for j, e in enumerate(dofs) if j != i])
        u, s, _ = np.linalg.svd(p[np.ix_(d, rest)], full_matrices=False)
        bases.append(u[:, :keep(s)])
    return bases


def _assemble(p, dofs, bases):
    out = np.zeros_like(p)
    for i, di in enumerate(dofs):
        out[np.ix_(di, di)] = p[np.ix_(di, di)]
        for j, dj in enumerate(dofs):
            if i != j:
                s = bases[i].T @ p[np.ix_(di, dj)] @ bases[j]
                out[np.ix_(di, dj)] = bases[i] @ s @ bases[j].T
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default="tripod_coarse")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from tripod import fem
    from tripod.fem.mesh import load_mesh

    m = load_mesh(a.mesh)
    body = fem.make_body(m, config=fem.SimConfig(precond_compression=None))
    p = np.asarray(body.precond, np.float64)
    n, n3 = body.n_nodes, p.shape[0]
    x = np.asarray(body.rest_x)
    chol = np.linalg.cholesky(np.linalg.inv(p))
    w, v = np.linalg.eigh(p)
    w, v = w[::-1], v[:, ::-1]
    rows = []

    def row(scheme, clusters, setting, approx, macs):
        e = np.linalg.eigvalsh(chol.T @ approx @ chol)
        r = dict(scheme=scheme, clusters=clusters, setting=setting, ratio=macs / n3 ** 2,
                 eig_min=float(e.min()), eig_max=float(e.max()))
        rows.append(r)
        print(f"{scheme:8s} {clusters:3d} {setting:>10}  ratio {r['ratio']:.3f}  "
              f"eig {r['eig_min']:.4f} … {r['eig_max']:.4f}")

    def groups_dofs(groups):
        return [np.concatenate([c * n + g for c in range(3)]) for g in groups if len(g)]

    for c in (6, 8, 12):
        _, label = scipy.cluster.vq.kmeans2(x, c, minit="++", seed=1)
        dofs = groups_dofs([np.flatnonzero(label == i) for i in range(c)])
        for tol in (1e-2, 1e-3, 1e-4, 1e-5):
            bases = _cluster_bases(p, dofs, lambda s, tol=tol: int((s > tol).sum()))
            sizes, ranks = [len(d) for d in dofs], [b.shape[1] for b in bases]
            macs = sum(s * s for s in sizes) + 2 * sum(map(np.multiply, sizes, ranks)) \
                + sum(ranks) ** 2
            row("cluster", len(dofs), f"abs {tol:g}", _assemble(p, dofs, bases), macs)
    for c in (3, 4, 6, 8):
        dofs = groups_dofs(_bisect(x, np.arange(n), c))
        size = max(len(d) for d in dofs)
        for k in (24, 32, 48, 64, 96):
            bases = _cluster_bases(p, dofs, lambda s, k=k: k)
            macs = c * size * size + 2 * c * size * k + (c * k) ** 2
            row("bisect", c, f"k {k}", _assemble(p, dofs, bases), macs)
    for c in (4, 8, 16):
        dofs = groups_dofs(_bisect(x, np.arange(n), c))
        for k in (16, 32, 64, 128):
            low = (v[:, :k] * w[:k]) @ v[:, :k].T
            approx, residual = low.copy(), p - low
            for d in dofs:
                approx[np.ix_(d, d)] += residual[np.ix_(d, d)]
            macs = 2 * n3 * k + sum(len(d) ** 2 for d in dofs)
            row("global", c, f"k {k}", approx, macs)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(dict(mesh=a.mesh, p0_norm=float(w[0]), rows=rows),
                                          indent=1))


if __name__ == "__main__":
    main()
