"""What a ``lax.cond`` costs XLA CPU around the robot's step (issue #18's roaming-slot tiers).

The smooth floor picks its roaming-slot tier (none, a subset of the copies, every copy) by a
``lax.cond`` on how many copies touch the floor off the feet. This times, in one process and
alternately (as ``experiments/ab_floor_cost.py``), the smooth step without roaming slots
(``smooth:0``, no branch) against the same step with a cond of two *identical* branches
wrapped around one part of it:

* ``step``: around ``pipeline._implicit_core`` (everything after the contact terms: where the
  branch stood before 2026-12-24, night),
* ``solve``: around ``pipeline._cable_solve`` (the cable-constrained CG solve alone: where the
  branch stands now, ``pipeline._slot_tiers``).

The branches compute the same, so any difference is the cond's::

    python experiments/ab_cond_overhead.py --copies 256 --rounds 12 --wrap step solve
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import ab_parser, compiled_step, time_rounds, write_result

from tripod.fem import pipeline as pl

TARGETS = {"step": "_implicit_core", "solve": "_cable_solve"}


def _wrapped(orig):
    """``orig`` called inside a cond of two identical branches on a data-dependent predicate
    (its first array argument's sum, always finite here)."""

    def f(*args):
        arrays = [a for a in args if isinstance(a, jax.Array) and a.ndim]
        return jax.lax.cond(jnp.sum(arrays[0]) > -1e30, lambda: orig(*args),
                            lambda: orig(*args))

    return f


def compiled_with_cond(where: str, copies: int, steps: int):
    """``compiled_step("smooth:0", ...)`` with the cond around ``TARGETS[where]``."""
    name = TARGETS[where]
    orig = getattr(pl, name)
    setattr(pl, name, _wrapped(orig))
    try:
        return compiled_step("smooth:0", copies, steps)
    finally:
        setattr(pl, name, orig)


def main(argv=None) -> dict:
    p = ab_parser(__doc__, [])
    p.set_defaults(steps=2, rounds=12, copies=256)
    p.add_argument("--wrap", nargs="+", choices=sorted(TARGETS), default=["step", "solve"])
    a = p.parse_args(argv)
    if a.copies < 1 or a.steps < 1 or a.rounds < 1:
        p.error("--copies, --steps and --rounds must be >= 1")
    fns = {"plain": compiled_step("smooth:0", a.copies, a.steps)}
    fns.update({w: compiled_with_cond(w, a.copies, a.steps) for w in a.wrap})
    times = time_rounds(fns, a.rounds, a.steps, a.copies)
    res = dict(copies=a.copies, steps=a.steps, rounds=a.rounds,
               device=str(jax.devices()[0].device_kind), variants={})
    base = np.array(times["plain"])
    for k, t in times.items():
        ratio = float(np.median(np.array(t) / base))
        res["variants"][k] = dict(us_per_copy_step_median=round(float(np.median(t)), 1),
                                  rounds=[round(x, 1) for x in t],
                                  ratio_to_plain_per_round_median=round(ratio, 3))
        label = "no cond" if k == "plain" else f"cond around {k}"
        print(f"{a.copies} copies  {label:<17} median {np.median(t):7.1f} µs per "
              f"copy-step  ÷ no cond per round {ratio:.3f}", flush=True)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
