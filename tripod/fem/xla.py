"""Workarounds for XLA CPU (jaxlib 0.10.2), each with the measurement that motivated it.

They change how a computation is scheduled, never what it computes: ``materialise`` forces a
value into memory once (XLA would recompute cheap producers inside every consumer),
``sparse_matmul`` pads BCSR products to a column count XLA handles well,
``PLANES_MIN_BATCH`` is where the element kernels switch to lists of (E, B) planes, and
``SYSID_COMPILER_OPTIONS`` keeps the fits clear of a YNNPACK crash.

One workaround is a way of writing code, not a function here: a sum over a leading axis of a
copies-minor array into a large output (the 3 components of a (3, N, B) field into (N, B);
the embedding nodes of a (3, C, P, K, B) gather; the components and points of the cable
columns' (3, C, P, M, B) product) is written as explicit adds of its slices (as
``tripod.fem.contact.ndot`` and ``tripod.fem.elements.matvec`` do), not as ``jnp.sum`` or an
``einsum``. XLA CPU turned those reductions into YNNPACK reduction fusions that ran 20–300×
slower: (3, 396, 1,024) → (396, 1,024) took 3.4 µs per copy against 0.1, and the contact's
friction diagnostic 16 µs per copy at 1,024 copies and 120 µs at 4,096, against 0.4
(``experiments/README.md``). Sums into (B,), or over a middle axis into a small output, were
not affected.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

#: From this many copies on, the element kernels run on lists of (E, B) planes (for a few
#: copies the stacked arrays are faster: 1 copy of the leg ran 35 % slower on planes).
PLANES_MIN_BATCH = 16

#: Compiler options of the system identification programs (``jax.jit(...,
#: compiler_options=SYSID_COMPILER_OPTIONS)``): YNNPACK limited to single dot products. With
#: its wider default, jaxlib 0.10.2 on an AMD EPYC host segfaulted inside a YNNPACK transpose
#: fusion (``slinky::fuse_contiguous_dims``) running the vmapped Levenberg–Marquardt step of a
#: dynamic leg fit (two starts; one start ran), every time. Per program, not process-wide
#: (``XLA_FLAGS``): the narrower setting fuses other programs differently, and the batched
#: trainer's agreement with a single run (tests/train/test_sweep.py, 2e-3) then drifted to
#: 0.45 % after three evaluations on that host.
SYSID_COMPILER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


@jax.custom_jvp
def materialise(tree):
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


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    return materialise(primals[0]), tangents[0]


def materialise_contact(cs):
    """A :class:`tripod.fem.contact.ContactSet` with all its arrays (every field but the
    static ``normal``) computed once (see :func:`materialise`)."""
    names = [f.name for f in dataclasses.fields(cs) if f.name != "normal"]
    vals = materialise(tuple(getattr(cs, k) for k in names))
    return dataclasses.replace(cs, **dict(zip(names, vals, strict=True)))


def sparse_matmul(k, q):
    """``k @ q`` for a shared sparse (BCSR) matrix k (n, n) and q (n, m), with m padded to a
    multiple of 8: XLA CPU's BCSR product took 4–5× longer for 1, 2, 4 or 12 columns than for
    8 or 16 (tripod rest stiffness, 3n = 1,188: ~390 µs for 1 column, ~90 µs for 16)."""
    m = q.shape[-1]
    pad = -m % 8
    if not pad:
        return k @ q
    return (k @ jnp.pad(q, ((0, 0), (0, pad))))[:, :m]
