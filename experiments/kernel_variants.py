"""The corotational stiffness product (one CG iteration's element work) in other forms, timed
alternately in one process against the library's (issue #17).

Each variant computes ``Σ_e Q_e K0_e Q_eᵀ p`` for ``tripod_coarse`` at ``--copies`` copies
(random rotations from a perturbed rest shape, random directions), inside a jitted loop of
``--steps`` products (default 8; each normalised, so no product can be hoisted). Printed and
written: the median µs per copy and product over ``--rounds`` alternating rounds, and the
largest difference from the library's product relative to its largest entry::

    python experiments/kernel_variants.py --copies 1024 --rounds 8 \\
        --variants lib chunk-loop:32 chunk-map:64 q:float16 mat:L+sig gather:component

A variant is one of
  ``lib``                 the library's XLA kernel: gather, gradient planes, stress, scatter;
  ``fused``               ``SimConfig(element_kernel="fused")``: one C++ pass per product
                          (:mod:`tripod.fem.fused`);
  ``chunk-loop:<E>``      a ``fori_loop`` over chunks of E elements, each chunk's nodal
                          vectors scatter-added into the loop's node field;
  ``chunk-map:<E>``       ``lax.map`` over the chunks, one scatter after;
  ``q:<dtype>``           the rotation planes stored as float16 or bfloat16;
  ``mat:<a>[+<b>…]``      intermediates put into memory at G (gradient), L (Qᵀ G), sig (the
                          stress; the library's choice alone) and S (Q σ);
  ``gather:<form>``       the node gather per component (``component``: three (4, E, B)
                          gathers), per plane (``plane``: twelve (E, B)), or from a node-major
                          copy (``node``: (N, 3, B));
  ``part:<piece>``        a piece of the library's product alone: ``gather-scatter`` (the
                          gather summed straight back), ``no-scatter`` (the nodal vectors
                          reduced by a max instead), ``scatter`` (of given nodal vectors).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import ab_parser, parse_ab_args, write_result

from tripod import fem
from tripod.cli.bench import _scene
from tripod.fem import elements as el
from tripod.fem import fused
from tripod.fem.elements import _entry
from tripod.fem.xla import materialise

MAT_POINTS = ("G", "L", "sig", "S")
GATHERS = ("component", "plane", "node")
PARTS = ("gather-scatter", "no-scatter", "scatter")


def _flat_planes(planes, rows: int, cols: int):
    """Nested plane lists ``[r][c]`` put into memory (one :func:`materialise`)."""
    flat = materialise(tuple(planes[r][c] for r in range(rows) for c in range(cols)))
    return [[flat[cols * r + c] for c in range(cols)] for r in range(rows)]


def stress_product(G, Q, lam, mu, vol, grad_n, points=("sig",)):
    """``el.corotational_stress_product`` (direction form) with its intermediates put into
    memory at ``points`` (a subset of :data:`MAT_POINTS`); ``("sig",)`` is the library's."""
    if "G" in points:
        G = _flat_planes(G, 3, 3)
    L = [[_entry(Q, 0, a) * _entry(G, 0, j) + _entry(Q, 1, a) * _entry(G, 1, j)
          + _entry(Q, 2, a) * _entry(G, 2, j) for j in range(3)] for a in range(3)]
    if "L" in points:
        L = _flat_planes(L, 3, 3)
    tr = L[0][0] + L[1][1] + L[2][2]
    sig = [[mu * (L[a][j] + L[j][a]) + (lam * tr if a == j else 0.0) for j in range(3)]
           for a in range(3)]
    if "sig" in points:
        upper = iter(materialise(tuple(sig[a][j] for a in range(3) for j in range(a, 3))))
        sym = {(a, j): next(upper) for a in range(3) for j in range(a, 3)}
        sig = [[sym[min(a, j), max(a, j)] for j in range(3)] for a in range(3)]
    v = vol[:, None]
    S = [[(_entry(Q, c, 0) * sig[0][j] + _entry(Q, c, 1) * sig[1][j]
           + _entry(Q, c, 2) * sig[2][j]) * v for j in range(3)] for c in range(3)]
    if "S" in points:
        S = _flat_planes(S, 3, 3)
    g = [[grad_n[:, i, j][:, None] for j in range(3)] for i in range(4)]
    return jnp.stack([jnp.stack([S[c][0] * g[i][0] + S[c][1] * g[i][1] + S[c][2] * g[i][2]
                                 for i in range(4)]) for c in range(3)])


def _grad(xe, grad_n):
    """Gradient planes ``[c][j]`` from gathered nodes indexed ``xe[c][i]`` (E, B)."""
    g = [[grad_n[:, i, j][:, None] for j in range(3)] for i in range(4)]
    return [[xe[c][0] * g[0][j] + xe[c][1] * g[1][j] + xe[c][2] * g[2][j] + xe[c][3] * g[3][j]
             for j in range(3)] for c in range(3)]


def parse(variant: str):
    """``"chunk-loop:32"`` → ("chunk-loop", "32"); a bad variant raises ValueError."""
    kind, _, arg = variant.partition(":")
    ok = {"lib": lambda a: not a, "fused": lambda a: not a,
          "chunk-loop": lambda a: a.isdigit() and int(a) >= 1,
          "chunk-map": lambda a: a.isdigit() and int(a) >= 1,
          "q": lambda a: a in ("float16", "bfloat16"),
          "mat": lambda a: bool(a) and all(p in MAT_POINTS for p in a.split("+")),
          "gather": lambda a: a in GATHERS,
          "part": lambda a: a in PARTS}
    if kind not in ok or not ok[kind](arg):
        raise ValueError(f"unknown variant {variant!r}: see the module docstring")
    return kind, arg


def problem(copies: int, seed: int = 0):
    """(body, Q (3, 3, E, B), direction p (3, N, B), nodal vectors (3, 4, E, B), λ, μ)."""
    body, _, _ = _scene("tripod_coarse", fem.SimConfig())
    n = body.n_nodes
    rng = np.random.default_rng(seed)
    x = jnp.asarray(np.asarray(body.rest_x).T[:, :, None]
                    + rng.normal(0.0, 1.0, (3, n, copies)), jnp.float32)
    xe = el.gather_elements(x, body.tets)
    q = el.rotations(el.grad_field(xe, body.grad_n), xe, body.rest_frame, "large")
    p = jnp.asarray(rng.normal(0.0, 1.0, (3, n, copies)), jnp.float32)
    fe = jnp.asarray(rng.normal(0.0, 1.0, (3, 4, body.n_tets, copies)), jnp.float32)
    lam = jnp.full((copies,), 1000.0, jnp.float32)
    mu = jnp.full((copies,), 7000.0, jnp.float32)
    return body, q, p, fe, lam, mu


def product(variant: str, body, Q, lam, mu):
    """The variant's product as a function of its input (p, or the nodal vectors for
    ``part:scatter``), and whether its output is a node field like p."""
    kind, arg = parse(variant)
    n, e, tets, grad_n, vol = body.n_nodes, body.n_tets, body.tets, body.grad_n, body.vol
    qp = el.planes(Q)

    def lib(p):
        G = el.grad_planes(el.gather_elements(p, tets), grad_n)
        return el.scatter_nodes(el.corotational_stress_product(
            G, qp, lam, mu, vol, grad_n, False), tets, n)

    if kind == "lib":
        return lib, True
    if kind == "fused":
        xla = functools.partial(el.element_product, n_nodes=n, planes_=True,
                                subtract_identity=False)
        return (lambda p: fused.corot_product(xla, p, Q, lam, mu, tets, grad_n, vol, 0.0)), True
    if kind == "part":
        if arg == "scatter":
            return (lambda fe: el.scatter_nodes(fe, tets, n)), False
        if arg == "gather-scatter":
            return (lambda p: el.scatter_nodes(el.gather_elements(p, tets), tets, n)), True
        return (lambda p: el.corotational_stress_product(
            el.grad_planes(el.gather_elements(p, tets), grad_n), qp, lam, mu, vol, grad_n,
            False)), False
    if kind == "q":
        low = [[Q[i, j].astype(arg) for j in range(3)] for i in range(3)]

        def f(p):
            q32 = [[low[i][j].astype(jnp.float32) for j in range(3)] for i in range(3)]
            G = el.grad_planes(el.gather_elements(p, tets), grad_n)
            return el.scatter_nodes(el.corotational_stress_product(
                G, q32, lam, mu, vol, grad_n, False), tets, n)
        return f, True
    if kind == "mat":
        points = tuple(arg.split("+"))
        return (lambda p: el.scatter_nodes(stress_product(
            el.grad_planes(el.gather_elements(p, tets), grad_n), qp, lam, mu, vol, grad_n,
            points), tets, n)), True
    if kind == "gather":
        idx = tets.T  # (4, E)

        def f(p):
            if arg == "component":
                xe = [p[c][idx] for c in range(3)]
            elif arg == "plane":
                xe = [[p[c][tets[:, i]] for i in range(4)] for c in range(3)]
            else:
                g = jnp.transpose(p, (1, 0, 2))[idx]  # (4, E, 3, B)
                xe = [[g[i, :, c] for i in range(4)] for c in range(3)]
            return el.scatter_nodes(el.corotational_stress_product(
                _grad(xe, grad_n), qp, lam, mu, vol, grad_n, False), tets, n)
        return f, True
    # element chunks: padded with empty elements (zero volume and gradients)
    ec = int(arg)
    nc = -(-e // ec)
    pad = nc * ec - e
    tets_p = jnp.concatenate([tets, jnp.zeros((pad, 4), tets.dtype)])
    grad_p = jnp.concatenate([grad_n, jnp.zeros((pad, 4, 3), grad_n.dtype)])
    vol_p = jnp.concatenate([vol, jnp.zeros((pad,), vol.dtype)])
    q_p = jnp.concatenate([Q, jnp.zeros((3, 3, pad, Q.shape[-1]), Q.dtype)], 2)

    def chunk(p, k):
        def sl(a, axis):
            return jax.lax.dynamic_slice_in_dim(a, k * ec, ec, axis)
        t, g = sl(tets_p, 0), sl(grad_p, 0)
        G = el.grad_planes(el.gather_elements(p, t), g)
        return el.corotational_stress_product(G, el.planes(sl(q_p, 2)), lam, mu, sl(vol_p, 0),
                                              g, False), t

    if kind == "chunk-loop":
        def f(p):
            def body_fn(k, acc):
                fe, t = chunk(p, k)
                return acc.at[:, t.T.reshape(-1)].add(fe.reshape(3, -1, p.shape[-1]))
            return jax.lax.fori_loop(0, nc, body_fn, jnp.zeros_like(p))
        return f, True

    def f(p):
        fe = jax.lax.map(lambda k: chunk(p, k)[0], jnp.arange(nc))  # (nc, 3, 4, ec, B)
        fe = jnp.moveaxis(fe, 0, 2).reshape(3, 4, nc * ec, p.shape[-1])
        return el.scatter_nodes(fe, tets_p, n)
    return f, True


def main(argv=None) -> dict:
    p = ab_parser(__doc__, ["lib", "chunk-loop:32", "mat:L+sig"])
    a = parse_ab_args(p, argv, check=parse)
    body, Q, p0, fe0, lam, mu = problem(a.copies)
    ref = jax.jit(product("lib", body, Q, lam, mu)[0])(p0)
    runs, errors = {}, {}
    for v in a.variants:
        f, node_out = product(v, body, Q, lam, mu)
        arg = p0 if parse(v) != ("part", "scatter") else fe0

        def loop(x, f=f, node_out=node_out):
            def one(_, x):
                y = f(x)
                return y / jnp.max(jnp.abs(y)) if node_out else x + 1e-9 * jnp.max(y)
            return jax.lax.fori_loop(0, a.steps, one, x)

        fn = jax.jit(loop).lower(arg).compile()
        fn(arg).block_until_ready()
        runs[v] = (fn, arg)
        if node_out and parse(v)[0] != "part":
            out = jax.jit(f)(p0)
            errors[v] = float(jnp.max(jnp.abs(out - ref)) / jnp.max(jnp.abs(ref)))
    times = {v: [] for v in runs}
    for _ in range(a.rounds):
        for v, (fn, arg) in runs.items():
            t0 = time.perf_counter()
            fn(arg).block_until_ready()
            times[v].append(1e6 * (time.perf_counter() - t0) / a.steps / a.copies)
    base = np.median(times[a.variants[0]])
    res = dict(copies=a.copies, products=a.steps, rounds=a.rounds,
               device=str(jax.devices()[0].device_kind), variants={})
    for v in a.variants:
        med = float(np.median(times[v]))
        res["variants"][v] = dict(us_per_copy_product_median=round(med, 2),
                                  ratio_to_first=round(med / base, 3),
                                  rounds=[round(t, 2) for t in times[v]],
                                  relative_difference=errors.get(v))
        err = f"  difference {errors[v]:.1e}" if v in errors else ""
        print(f"{a.copies} copies  {v:<22} {med:7.2f} µs per copy-product  ÷ first "
              f"{med / base:.3f}{err}  (rounds {np.round(times[v], 1).tolist()})", flush=True)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
