"""How many copies touch the floor off the feet, step by step (issue #18's roaming slots).

The smooth floor's preconditioner is exact on the 24 foot nodes (static slots) and, per copy,
on up to 8 more contacts (roaming slots), built from 64 copies on for a subset of the copies
only (``ROAMING_SHARE``, or 4× it in a burst; :func:`tripod.fem.precond.roaming_shares`). A
step in which more copies touch off the feet than the largest subset holds builds them for
every copy. This counts, from the settled state under the bench's commands (new uniform
0..25 mm every ``--hold`` steps, at most 500 mm/s), the copies with a contact off the feet in
each step, and how many of them are more than grazes: ``D · P0ⱼⱼ`` above 1e-3 / 1e-1 at some
node (the correction a slot makes is ≈ D P0ⱼⱼ / (1 + D P0ⱼⱼ); D the contact's stiffness
trace, P0ⱼⱼ the nominal inverse's diagonal there)::

    python experiments/roaming_need.py --copies 1024 --steps 16 \
        --out experiments/bench/slot-factor/roaming-need-1024.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import write_result

from tripod import fem
from tripod.cli.bench import _scene
from tripod.fem import contact as con
from tripod.fem import precond as pc
from tripod.fem.operators import batched_params


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--hold", type=int, default=1, help="steps each random command is held")
    p.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    a = p.parse_args(argv)
    if a.copies < 1 or a.steps < 1 or a.hold < 1:
        p.error("--copies, --steps and --hold must be >= 1")
    cfg = fem.SimConfig(tangent="element", cg_iters=4, max_cable_speed=500.0)
    body, params, s0 = _scene("tripod_coarse", cfg, True, 1, "scene", "smooth", None)
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (a.copies,) + x.shape), s0)
    rng = np.random.default_rng(0)
    controls = rng.uniform(0, 25, (a.steps, a.copies, body.n_cables)).astype(np.float32)
    step = jax.jit(lambda s, u: fem.step_batch(body, params, s, u))
    n = body.n_nodes
    diag = np.diag(np.asarray(body.precond))
    p0 = np.stack([diag[c * n + np.asarray(body.roam_nodes)] for c in range(3)]).mean(0)

    @jax.jit
    def scores(s):  # (B,) the largest D · P0ⱼⱼ off the feet per copy
        x, v = jnp.transpose(s.x, (2, 1, 0)), jnp.transpose(s.v, (2, 1, 0))
        pb = batched_params(params, a.copies, x.dtype)
        cs = con.smooth_terms(body.config.floor, body.contact_mask, x, v, pb["friction"],
                              pb["mass"], body.config.dt)
        return jnp.max(pc.roaming_score(body, cs) * jnp.asarray(p0, x.dtype)[:, None], 0)

    sizes = [pc.roaming_copies(body.replace(contact_roaming_share=s), a.copies)
             for s in pc.roaming_shares(body, a.copies)]
    rows = []
    for k in range(a.steps):
        sc = np.asarray(scores(state))
        rows.append(dict(step=k, touching=int((sc > 0).sum()), above_1e3=int((sc > 1e-3).sum()),
                         above_1e1=int((sc > 1e-1).sum())))
        state = step(state, controls[(k // a.hold) * a.hold])
    print(f"{a.copies} copies, subsets {sizes}; copies touching off the feet per step: "
          f"{[r['touching'] for r in rows]}; of them D·P0 > 0.1: "
          f"{[r['above_1e1'] for r in rows]}")
    res = dict(copies=a.copies, steps=a.steps, hold=a.hold, subsets=sizes, per_step=rows)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
