r"""Ways to factor the contact slots' matrix W (B, 72, 72), timed alone (issue #18).

The smooth floor's static slots give each copy an SPD W of 3·24 = 72 rows every step; the
step keeps ``L⁻¹`` (``W = L Lᵀ``) from a Cholesky and :func:`tripod.fem.precond.lower_inverse`
(which padded 72 to 96 until 2026-12-24's evening; now it merges the blocks of 48 and 24
rows last). Each variant is jitted and timed on random SPD matrices (median of 9
runs, µs per copy), with its largest error against ``inv(cholesky(W))`` relative to that
inverse's largest entry::

    python experiments/slot_factor_micro.py --copies 1024 \
        --out experiments/bench/slot-factor/micro-1024.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem.precond import lower_inverse


def split_factor(w):
    """``L⁻¹`` with W split into a leading block of the largest size n₁ = 3·2ᵏ < n and its
    Schur complement (72 = 48 + 24: both without padding):
    ``[[L_A⁻¹, 0], [−L_S⁻¹ Y L_A⁻¹, L_S⁻¹]]``."""
    n = w.shape[-1]
    n1 = 3
    while 2 * n1 < n:
        n1 *= 2
    la_inv = lower_inverse(jnp.linalg.cholesky(w[:, :n1, :n1]))
    y = w[:, n1:, :n1] @ jnp.swapaxes(la_inv, 1, 2)
    ls_inv = lower_inverse(jnp.linalg.cholesky(w[:, n1:, n1:] - y @ jnp.swapaxes(y, 1, 2)))
    top = jnp.concatenate([la_inv, jnp.zeros((w.shape[0], n1, n - n1), w.dtype)], 2)
    return jnp.concatenate([top, jnp.concatenate([-(ls_inv @ y) @ la_inv, ls_inv], 2)], 1)


def variants(n: int):
    """name → (function of W, or of L for "alone (of L)"; whether it returns L⁻¹)."""
    eye = jnp.eye(n, dtype=jnp.float32)

    def trsm(w):
        return jax.lax.linalg.triangular_solve(jnp.linalg.cholesky(w),
                                               jnp.broadcast_to(eye, w.shape), left_side=True,
                                               lower=True)

    return {
        "cholesky + lower_inverse (the step's)":
            (lambda w: lower_inverse(jnp.linalg.cholesky(w)), True),
        "cholesky alone": (jnp.linalg.cholesky, False),
        "lower_inverse alone (of L)": (lower_inverse, True),
        "jnp.linalg.inv (LU; W⁻¹, not L⁻¹)": (jnp.linalg.inv, False),
        "cholesky + LAPACK triangular solve against I": (trsm, True),
        "split: leading 3·2ᵏ block + Schur complement (72 = 48 + 24; unpadded)":
            (split_factor, True),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--size", type=int, default=72)
    p.add_argument("--out", help="JSON file for the results")
    a = p.parse_args(argv)
    b, n = a.copies, a.size
    m = jax.random.normal(jax.random.PRNGKey(0), (b, n, n), jnp.float32)
    w = jax.block_until_ready(m @ jnp.swapaxes(m, 1, 2) / n + jnp.eye(n))
    low = jax.block_until_ready(jnp.linalg.cholesky(w))
    ref = np.linalg.inv(np.asarray(low, np.float64))
    rows = []
    for name, (f, gives_l_inv) in variants(n).items():
        g = jax.jit(f)
        arg = low if "(of L)" in name else w
        r = np.asarray(jax.block_until_ready(g(arg)))
        err = (float(np.max(np.abs(np.tril(r) - ref)) / np.max(np.abs(ref))) if gives_l_inv
               else None)
        ts = []
        for _ in range(9):
            t0 = time.perf_counter()
            jax.block_until_ready(g(arg))
            ts.append(time.perf_counter() - t0)
        us = float(np.median(ts)) / b * 1e6
        rows.append(dict(variant=name, us_per_copy=round(us, 1), rel_error=err))
        print(f"{us:7.1f} µs per copy  {name}" + (f"  (error {err:.1e})" if err else ""))
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(dict(copies=b, size=n, backend=jax.default_backend(), rows=rows), fh,
                      indent=1)


if __name__ == "__main__":
    main()
