"""In-process A/B of the robot's step: the free robot against the robot on the floor, timed
alternately in one process (issue #18's floor ÷ free ratio).

Two bench processes on this VM differ by ±20 % for the same program; timed alternately in one
process the variants share the machine's state, so their ratio is steadier. Every variant is
compiled first, then ``--rounds`` rounds run each once: ``--steps`` steps (one ``lax.scan``)
from the scene's start (the free robot from rest, the floor scene from its settled state),
new uniform 0..25 mm commands every step, reached at most at 500 mm/s (the bench's
settings: element tangent, 4 CG iterations). Prints and writes the median µs per copy-step
of each variant and its ratio to the free robot's median::

    python experiments/ab_floor_cost.py --copies 1024 --variants free smooth:8 smooth:4 smooth:0
    python experiments/ab_floor_cost.py --copies 256 --variants free smooth:8 projected

A variant is ``free`` or ``<friction model>[:<roaming slots>]`` (the scene's slots when
omitted).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.cli.bench import _scene


def _parse(variant: str):
    """``free`` → None; ``smooth:8`` → ("smooth", 8); ``projected`` → ("projected", None)."""
    if variant == "free":
        return None
    model, _, slots = variant.partition(":")
    if model not in ("projected", "lagged", "smooth"):
        raise ValueError(f"unknown variant {variant!r}: free or <friction model>[:<slots>]")
    if slots and not slots.isdigit():
        raise ValueError(f"variant {variant!r}: the roaming slots must be a count >= 0")
    return model, int(slots) if slots else None


def compiled_step(variant: str, copies: int, steps: int, seed: int = 0):
    """The jitted ``steps``-step scan of ``variant`` for ``copies`` copies, compiled, with
    its inputs: ``(fn, state, controls)``."""
    cfg = fem.SimConfig(tangent="element", cg_iters=4, max_cable_speed=500.0)
    spec = _parse(variant)
    if spec is None:
        body, params, s0 = _scene("tripod_coarse", cfg)
    else:
        model, slots = spec
        body, params, s0 = _scene("tripod_coarse", cfg, True, 2 if model == "projected" else 1,
                                  "scene", model, slots)
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), s0)
    rng = np.random.default_rng(seed)
    controls = jnp.asarray(rng.uniform(0.0, 25.0, (steps, copies, body.n_cables)), jnp.float32)

    def run(s, c):
        return jax.lax.scan(lambda st, u: (fem.step_batch(body, params, st, u), None), s, c)[0]

    fn = jax.jit(run).lower(state, controls).compile()
    fn(state, controls).x.block_until_ready()
    return fn, state, controls


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--variants", nargs="+", default=["free", "smooth:8", "smooth:0"])
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    a = p.parse_args(argv)
    try:
        for v in a.variants:
            _parse(v)
    except ValueError as e:
        p.error(str(e))  # one line, exit code 2
    if a.copies < 1 or a.steps < 1 or a.rounds < 1:
        p.error("--copies, --steps and --rounds must be >= 1")
    fns = {v: compiled_step(v, a.copies, a.steps) for v in a.variants}
    times = {v: [] for v in fns}
    for _ in range(a.rounds):
        for v, (fn, s, c) in fns.items():
            t0 = time.perf_counter()
            fn(s, c).x.block_until_ready()
            times[v].append(1e6 * (time.perf_counter() - t0) / a.steps / a.copies)
    med = {v: float(np.median(t)) for v, t in times.items()}
    free = med.get("free")
    res = dict(copies=a.copies, steps=a.steps, rounds=a.rounds,
               device=str(jax.devices()[0].device_kind), variants={})
    for v in fns:
        ratio = med[v] / free if free else None
        res["variants"][v] = dict(us_per_copy_step_median=round(med[v], 1),
                                  rounds=[round(t, 1) for t in times[v]],
                                  ratio_to_free=None if ratio is None else round(ratio, 3))
        print(f"{a.copies} copies  {v:<14} median {med[v]:7.1f} µs per copy-step"
              + ("" if ratio is None else f"  ÷ free {ratio:.3f}")
              + f"  (rounds {np.round(times[v]).astype(int).tolist()})", flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
