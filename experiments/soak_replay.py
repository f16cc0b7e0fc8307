"""Replay the copies that went bad in a soak (``experiments/soak.py --dump``), alone, step by
step, under solver variants, to see what throws them: the cable tensions, the floor force, the
linear solve's residual and the worst element around the step where each first went bad::

    python experiments/soak.py --friction-model smooth --dump runs/soak.npz --out runs/soak.json
    python experiments/soak_replay.py --soak runs/soak.json --dump runs/soak.npz \\
        --variants base cg_iters_20 --out runs/soak-replay.json

Each variant starts from the bad copy's saved chunk-start state with that chunk's commands.
The replays run as one batch of the bad copies (copies do not interact, so it is each copy
alone up to round-off).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from soak import bad_steps, soak_scene  # this folder, on sys.path when run as a script

from tripod import fem

#: name → (SimConfig overrides on top of the soak's configuration, tripod_scene overrides).
#: ``base`` is the soak's configuration on today's scene defaults (since the roaming slots,
#: 8 on the smooth contact); ``roaming_0`` is the one before them.
VARIANTS = {
    "base": ({}, {}),
    "cg_iters_12": ({"cg_iters": 12}, {}),
    "cg_iters_20": ({"cg_iters": 20}, {}),
    "newton_2": ({"newton_iters": 2}, {}),
    "roaming_0": ({}, {"roaming_slots": 0}),
    "roaming_4": ({}, {"roaming_slots": 4}),
    "roaming_8": ({}, {"roaming_slots": 8}),
    "roaming_16": ({}, {"roaming_slots": 16}),
    "roaming_0_cg_iters_20": ({"cg_iters": 20}, {"roaming_slots": 0}),
}


def replay(soak_args: dict, dump, copies: list[int], variant: str) -> dict:
    """Per-step traces (steps of the chunk, copies) of one variant → dict of lists."""
    cfg_kw, scene_kw = VARIANTS[variant]
    sc = soak_scene(soak_args, cfg_kw, **scene_kw)
    floor = sc.body.config.floor
    body, params = sc.body, sc.params
    treedef = jax.tree_util.tree_structure(sc.settled)
    n_leaves = treedef.num_leaves
    states = [jax.tree_util.tree_unflatten(treedef, [dump[f"c{c}_leaf{k}"]
                                                     for k in range(n_leaves)])
              for c in copies]
    s = jax.tree_util.tree_map(lambda *z: jnp.stack(z), *states)
    u = jnp.asarray(np.stack([dump[f"c{c}_u"] for c in copies], 1))  # (steps, B, C)
    # nodes outside the preconditioner's exact (slot) set: their contact stiffness is unseen
    off_slots = np.ones(body.n_nodes, bool)
    off_slots[np.asarray(body.slot_nodes)] = False
    off_slots = jnp.asarray(off_slots)

    @jax.jit
    def run(s, u):
        def f(s, u):
            s = fem.step_batch(body, params, s, u)
            ke = 0.5 * params.mass * jnp.sum(body.mass_w[None, :, None] * s.v**2, axis=(1, 2))
            fc = jnp.linalg.norm(s.contact, axis=2)  # (B, N)
            off = jnp.where(off_slots[None], fc, 0.0)
            return s, {"min_det_F": fem.min_volume_ratio(body, s.x),
                       "max_contact_force_off_slots_mN": off.max(1),
                       "contacts_off_slots": (off > 0).sum(1),
                       "kinetic_energy_uJ": ke,
                       "max_abs_tension_mN": jnp.abs(s.tension).max(1),
                       "max_contact_force_mN": jnp.linalg.norm(s.contact, axis=2).max(1),
                       "lowest_node_mm": (s.x[..., 2] - floor.height).min(1),
                       "residual": s.diag.residual,
                       "cable_error_mm": s.diag.cable_error}

        return jax.lax.scan(f, s, u)[1]

    tr = jax.device_get(run(s, u))
    return {k: np.asarray(v).T.tolist() for k, v in tr.items()}  # (copies, steps)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--soak", required=True, help="the soak's JSON (its args and bad copies)")
    p.add_argument("--dump", required=True, help="the soak's --dump npz")
    p.add_argument("--variants", nargs="+", default=["base", "cg_iters_20"],
                   choices=sorted(VARIANTS))
    p.add_argument("--out", default="runs/soak-replay.json")
    a = p.parse_args(argv)
    soak = json.loads(Path(a.soak).read_text())
    dump = np.load(a.dump)
    copies = sorted(int(c) for c in soak["bad_copies"])
    if not copies:
        p.error(f"{a.soak} lists no bad copies")
    chunk0 = {c: int(dump[f"c{c}_chunk"]) * soak["args"]["chunk"] for c in copies}
    res = {"soak": a.soak, "copies": copies, "chunk_start_step": chunk0, "variants": {}}
    for name in a.variants:
        tr = replay(soak["args"], dump, copies, name)
        summary = {}
        for j, c in enumerate(copies):
            det = np.asarray(tr["min_det_F"][j])
            ke = np.asarray(tr["kinetic_energy_uJ"][j])
            bad = bad_steps(np.isfinite(ke), det, ke, soak["args"]["ke_limit"])
            first = int(bad.argmax()) if bad.any() else -1
            summary[c] = {"first_bad_step": chunk0[c] + first if first >= 0 else None,
                          "min_det_F": float(np.nanmin(det)), "max_ke_uJ": float(np.nanmax(ke)),
                          "trace": {k: v[j] for k, v in tr.items()}}
            print(f"{name:>12} copy {c:4d}: first bad step "
                  f"{summary[c]['first_bad_step']}, min det F {summary[c]['min_det_F']:.3g}, "
                  f"max KE {summary[c]['max_ke_uJ']:.3g} µJ")
        res["variants"][name] = summary
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
