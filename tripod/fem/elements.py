"""Linear tetrahedra: shape-function gradients, rotations, corotational and neo-Hookean forces.

Layout. The hot kernels work on a whole batch of copies at once, *component axes first and the
copy axis last*: node fields are ``(3, N, B)``, element matrices ``(3, 3, E, B)``, element
nodes ``(3, 4, E, B)`` (node of the element before the element, so every ``(E, B)`` plane is
contiguous). Gathering an element's nodes copies contiguous rows of ``B`` numbers, and every
3×3 product is unrolled into sums of products of ``(E, B)`` planes that XLA fuses into tight
vector loops. (Measured on the 2-core CI CPU, tripod_coarse, the stiffness product without its
scatter: 5.8 ms for 256 copies (49 M element-products/s), 39 ms for 1,024; with element-major
``(3, E, 4, B)`` nodes XLA copied every plane it sliced and the product took 20 / 91 ms.
``einsum`` contractions and broadcast-multiply-reduce 3×3 products were slower still.)
Per-copy material parameters are ``(B,)`` vectors broadcast along the last axis.

Corotational element (SOFA ``TetrahedronFEMForceField``, method ``"large"``). For element ``e`` with
rest positions ``X`` and current positions ``x`` the force on its nodes is::

    f_e = −Q K0_e (Qᵀ x − X)          tangent  K_e = −Q K0_e Qᵀ  (no dQ/dx term, as SOFA)

with ``K0_e`` the linear-elastic rest stiffness and ``Q`` the element rotation. We never form
``K0_e``: with shape gradients ``∇N_i`` (rest frame) ``K0_e p = V Σ_j σ(ε) ∇N``, where
``ε = sym(Σ_i p_i ⊗ ∇N_i)`` and ``σ = λ tr(ε) I + 2μ ε``. So one element product costs two
4×3×3 gradient contractions and two 3×3 rotations (≈130 multiply-adds) instead of a 12×12 matrix.

Rotation extraction (``rotation=`` option):
  * ``"large"`` (default, SOFA's): the Gram–Schmidt frame of edges (x1−x0, x2−x0):
    ``ê_x = (x1−x0)/|·|, ê_z = ê_x × (x2−x0)/|·|, ê_y = ê_z × ê_x``; ``Q = R_curᵀ R_rest`` with the
    frames as rows. Exact for rigid motions, node-order dependent under shear (as in SOFA).
  * ``"polar"``: the rotation factor of the polar decomposition of ``F`` by 8 scaled Newton
    iterations ``X ← ½(ζX + ζ⁻¹X⁻ᵀ)``; order independent, defined while ``det F > 0``.

Hyperelastic option: stable neo-Hookean (Smith et al. 2018, without the log term),
``Ψ(F) = μ/2 (I_C − 3) − μ (J − 1) + (λ + μ)/2 (J − 1)²`` whose linearisation at rest equals
linear elasticity with the same (λ, μ); forces and stiffness products by automatic
differentiation of the element energy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem.xla import materialise


def lame(E, nu):
    """Lamé parameters (λ, μ) from Young's modulus ``E`` (kPa ≡ kg/(mm·s²)) and Poisson ``nu``."""
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    return lam, mu


def shape_gradients(nodes: np.ndarray, tets: np.ndarray):
    """Rest-state element data (host, float64).

    Returns:
      grad_n: (E, 4, 3) gradients of the four linear shape functions (1/mm), rest frame.
      vol: (E,) rest volumes (mm³).
      dm_inv: (E, 3, 3) inverse of the rest edge matrix ``[X1−X0, X2−X0, X3−X0]`` (columns).
    """
    x = nodes[tets]
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    vol = np.linalg.det(dm) / 6.0
    dm_inv = np.linalg.inv(dm)
    g123 = dm_inv  # rows k of dm_inv are ∇N_{k+1}
    g0 = -g123.sum(axis=1, keepdims=True)
    grad_n = np.concatenate([g0, g123], axis=1)
    return grad_n, vol, dm_inv


def _cross(a, b):
    """Cross product of (3, ...) component-leading vectors."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                      a[0] * b[1] - a[1] * b[0]])


def _normalize(a):
    return a * jax.lax.rsqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def gram_schmidt_frame(e1, e2):
    """Rows of the orthonormal frame of edges e1, e2: (3, ...) → (3 rows, 3 comps, ...)."""
    ex = _normalize(e1)
    ez = _normalize(_cross(ex, e2))
    ey = _cross(ez, ex)
    return jnp.stack([ex, ey, ez])


def mtm(a, b):
    """``aᵀ @ b`` of (3, 3, ...) fields, unrolled."""
    return jnp.stack([jnp.stack([a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
                                 for j in range(3)]) for i in range(3)])


def mm(a, b):
    """``a @ b`` of (3, 3, ...) fields, unrolled."""
    return jnp.stack([jnp.stack([a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
                                 for j in range(3)]) for i in range(3)])


def _entry(a, i, j):
    """a[i, j] of a (3, 3, ...) array or of its nested plane lists. (Indexing an array as
    ``a[i][j]`` made the warped tangent 3× slower under XLA CPU: keep one indexing op.)"""
    return a[i][j] if isinstance(a, (list, tuple)) else a[i, j]


def matvec(a, v):
    """``a @ v`` for (3, 3, ...) matrices (or their :func:`planes`) and (3, ...) vectors."""
    return jnp.stack([_entry(a, i, 0) * v[0] + _entry(a, i, 1) * v[1] + _entry(a, i, 2) * v[2]
                      for i in range(3)])


def tmatvec(a, v):
    """``aᵀ @ v`` for (3, 3, ...) matrices (or their :func:`planes`) and (3, ...) vectors."""
    return jnp.stack([_entry(a, 0, i) * v[0] + _entry(a, 1, i) * v[1] + _entry(a, 2, i) * v[2]
                      for i in range(3)])


def gather_elements(x, tets):
    """(3, N, B) node field → (3, 4, E, B) element nodes, node-of-element major: each
    (E, B) plane ``[c, i]`` is contiguous. (Element-major (3, E, 4, B) interleaves the four
    nodes of an element, and XLA CPU then copied every plane it sliced: the whole stiffness
    product ran 2.3–3.5× slower, tripod_coarse at 256–1024 copies.)"""
    return x[:, tets.T]


def grad_planes(xe, grad_n):
    """Σ_i x_i ⊗ ∇N_i as nested lists ``[c][j]`` of (E, B) planes, for (3, 4, E, B) ``xe``.

    The stiffness product consumes these planes directly: stacking them into an array that
    the next stage slices again split the kernel into ~10 XLA CPU fusions inside the CG loop,
    each materialising its planes.
    """
    g = [[grad_n[:, i, j][:, None] for j in range(3)] for i in range(4)]
    return [[xe[c, 0] * g[0][j] + xe[c, 1] * g[1][j] + xe[c, 2] * g[2][j] + xe[c, 3] * g[3][j]
             for j in range(3)] for c in range(3)]


def planes(a):
    """A (3, 3, ...) array as nested lists ``[i][j]`` of its planes."""
    return [[a[i, j] for j in range(3)] for i in range(3)]


def grad_field(xe, grad_n):
    """Σ_i x_i ⊗ ∇N_i: (3, 4, E, B), (E, 4, 3) → (3, 3, E, B) (deformation gradient for x).

    Unrolled into sums of products of (E, B) planes: XLA fuses the gather and the products into
    one loop (an ``einsum`` here became a batched dot and ran 1.8× slower in the whole kernel).
    """
    g = [[grad_n[:, i, j][:, None] for j in range(3)] for i in range(4)]
    return jnp.stack([jnp.stack([xe[c, 0] * g[0][j] + xe[c, 1] * g[1][j]
                                 + xe[c, 2] * g[2][j] + xe[c, 3] * g[3][j]
                                 for j in range(3)]) for c in range(3)])


@jax.named_scope("rotations")
def rotations(F, xe, rest_frame, method: str = "large"):
    """Element rotations Q (3, 3, E, B) at the current configuration.

    Args:
      F: (3, 3, E, B) deformation gradients.
      xe: (3, 4, E, B) current element node positions.
      rest_frame: (3, 3, E) rest Gram–Schmidt frames (rows first).
      method: ``"large"`` or ``"polar"`` (see module docstring).
    """
    if method == "large":
        frame = gram_schmidt_frame(xe[:, 1] - xe[:, 0], xe[:, 2] - xe[:, 0])
        return mtm(frame, rest_frame[..., None])
    if method == "polar":
        return polar_rotation(F)
    raise ValueError(f"unknown rotation method {method!r}; use 'large' or 'polar'")


def det3(a):
    """Determinants of (3, 3, ...) fields."""
    return (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
            - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))


def second_moment(d, w=None):
    """Σ_n w_n (|d_n|² I − d_n d_nᵀ) of node offsets d (3, N, B) with weights w (N, B) (None:
    1): the inertia tensor about d's origin for masses w, (3, 3, B). The component products
    are written out and summed over the nodes (see :mod:`tripod.fem.xla`: as a reduction
    over the components and an einsum, 8–13 µs per copy at 1,024–4,096 copies)."""
    dw = d if w is None else d * w[None]
    sec = {(a, c): jnp.sum(dw[a] * d[c], 0) for a in range(3) for c in range(a, 3)}  # (B,)
    trace = sec[0, 0] + sec[1, 1] + sec[2, 2]
    return jnp.stack([jnp.stack([(trace if a == c else 0.0) - sec[min(a, c), max(a, c)]
                                 for c in range(3)]) for a in range(3)])


def inverse3(a):
    """Inverses of (3, 3, ...) fields (adjugate over determinant; the fields must be
    invertible)."""
    return jnp.swapaxes(_cofactor(a), 0, 1) / det3(a)


def _cofactor(a):
    """Cofactor matrix (= det · a⁻ᵀ) of (3, 3, ...) fields."""
    rows = []
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        row = []
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            row.append(a[i1, j1] * a[i2, j2] - a[i1, j2] * a[i2, j1])
        rows.append(jnp.stack(row))
    return jnp.stack(rows)


def _frobenius_sq(a):
    """Σ_ij a_ij² of (3, 3, ...) fields → (...), as explicit adds (see :mod:`tripod.fem.xla`)."""
    return sum(a[i, j] * a[i, j] for i in range(3) for j in range(3))


def polar_rotation(F, iters: int = 8):
    """Rotation factor of F = Q S by scaled Newton iterations (Higham); (3, 3, ...)."""

    def body(_, X):
        inv_t = _cofactor(X) / det3(X)
        fro = jnp.sqrt(_frobenius_sq(X))
        fro_inv = jnp.sqrt(_frobenius_sq(inv_t))
        zeta = jnp.sqrt(fro_inv / fro)
        return 0.5 * (zeta * X + inv_t / zeta)

    return jax.lax.fori_loop(0, iters, body, F)


def corotational_stress_product(G, Q, lam, mu, vol, grad_n, subtract_identity: bool):
    """Element nodal vectors of the corotational linear element for a gradient field.

    Computes ``V Q σ(sym(Qᵀ G − δ I)) ∇Nᵀ`` per element: ``Q K0_e Qᵀ p`` when ``G`` is the
    gradient of a direction field ``p`` (``subtract_identity=False``), and the elastic gradient
    ``−f_e = Q K0_e (Qᵀ x − X)`` when ``G`` is the deformation gradient of ``x``
    (``subtract_identity=True``).

    Args:
      G: (3, 3, E, B) gradient field, or nested lists ``[c][j]`` of its (E, B) planes
        (:func:`grad_planes`, the fast form).
      Q: (3, 3, E, B) element rotations, or their planes (:func:`planes`).
      lam, mu: (B,) Lamé parameters (kPa).
      vol: (E,) rest volumes (mm³).
      grad_n: (E, 4, 3) shape-function gradients (1/mm).
      subtract_identity: see above.

    Returns:
      (3, 4, E, B) nodal vectors (kg·mm/s²), to be summed into nodes.
    """
    L = [[_entry(Q, 0, a) * _entry(G, 0, j) + _entry(Q, 1, a) * _entry(G, 1, j)
          + _entry(Q, 2, a) * _entry(G, 2, j) for j in range(3)] for a in range(3)]
    if subtract_identity:
        for a in range(3):
            L[a][a] = L[a][a] - 1.0
    tr = L[0][0] + L[1][1] + L[2][2]
    sig = [[mu * (L[a][j] + L[j][a]) + (lam * tr if a == j else 0.0) for j in range(3)]
           for a in range(3)]
    # the stress's 6 entries into memory: fused into the (3, 4, E, B) output, XLA CPU's loop
    # recomputed the whole chain from the gradient planes for each of the 12 nodal entries
    # of an element (the free robot at 1,024 copies: 605–636 → 511–558 µs per copy-step)
    upper = iter(materialise(tuple(sig[a][j] for a in range(3) for j in range(a, 3))))
    sym = {(a, j): next(upper) for a in range(3) for j in range(a, 3)}
    sig = [[sym[min(a, j), max(a, j)] for j in range(3)] for a in range(3)]
    v = vol[:, None]
    S = [[(_entry(Q, c, 0) * sig[0][j] + _entry(Q, c, 1) * sig[1][j]
           + _entry(Q, c, 2) * sig[2][j]) * v
          for j in range(3)] for c in range(3)]
    g = [[grad_n[:, i, j][:, None] for j in range(3)] for i in range(4)]
    return jnp.stack([jnp.stack([S[c][0] * g[i][0] + S[c][1] * g[i][1] + S[c][2] * g[i][2]
                                 for i in range(4)]) for c in range(3)])


def element_product(p, Q, lam, mu, tets, grad_n, vol, *, n_nodes: int, planes_: bool,
                    subtract_identity: bool):
    """The corotational element's product summed into nodes, (3, N, B): gather, gradient,
    :func:`corotational_stress_product`, scatter. ``Σ_e Q_e K0_e Q_eᵀ p_e`` for directions p,
    or the elastic gradient ``Σ_e Q_e K0_e (Q_eᵀ p_e − X_e)`` for positions p
    (``subtract_identity``).

    Args:
      p: (3, N, B). Q: (3, 3, E, B) rotations, or their :func:`planes`. lam, mu: (B,) (kPa).
      tets: (E, 4). grad_n: (E, 4, 3) (1/mm). vol: (E,) (mm³).
      planes_: the fast form for big batches (gradient and rotation planes, see
        :data:`tripod.fem.xla.PLANES_MIN_BATCH`), else stacked arrays.
    """
    if planes_ and not isinstance(Q, (list, tuple)):
        Q = planes(Q)
    grad = grad_planes if planes_ else grad_field
    fe = corotational_stress_product(grad(gather_elements(p, tets), grad_n), Q, lam, mu, vol,
                                     grad_n, subtract_identity)
    return scatter_nodes(fe, tets, n_nodes)


def segment_sum_planes(flat, ids, n_segments: int):
    """Sum rows of (K, M, B) planes into (K, n_segments, B) by segment ids (M,)."""
    return jax.vmap(lambda f: jax.ops.segment_sum(f, ids, num_segments=n_segments))(flat)


def scatter_nodes(fe, tets, n_nodes: int):
    """Sum (3, 4, E, B) element nodal vectors into (3, N, B) node vectors."""
    flat = fe.reshape(fe.shape[0], -1, fe.shape[-1])
    return segment_sum_planes(flat, tets.T.reshape(-1), n_nodes)


def neo_hookean_density(F, lam, mu):
    """Stable neo-Hookean energy density (kPa) of (3, 3, E, B) fields → (E, B).

    ``Ψ = μ/2 (tr FᵀF − 3) − μ (J − 1) + (λ + μ)/2 (J − 1)²``; matches linear elasticity with
    (λ, μ) to first order, finite for inverted elements.
    """
    J = det3(F)
    ic = _frobenius_sq(F)
    return 0.5 * mu * (ic - 3.0) - mu * (J - 1.0) + 0.5 * (lam + mu) * (J - 1.0) ** 2
