"""In-process A/B of the step with an older ``SlotCorrection`` against the tree's.

Both programs are compiled in one process and timed alternately (less noisy on a shared VM
than two bench processes): ``--rounds`` rounds of ``--steps`` steps from the settled state of
the robot scene with new random 0..25 mm commands every step; prints the median µs per
copy-step of each and the largest position difference after the steps::

    git show c18043d:tripod/fem/precond.py > /tmp/precond_old.py
    python experiments/ab_slot_correction.py --old /tmp/precond_old.py --copies 1024
    python experiments/ab_slot_correction.py --old /tmp/precond_old.py --friction-model projected
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import jax.numpy as jnp
import numpy as np
from ab_floor_cost import compiled_step

from tripod.fem import precond


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--old", required=True, help="path of an older tripod/fem/precond.py")
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--friction-model", default="smooth")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=6)
    a = p.parse_args(argv)
    spec = importlib.util.spec_from_file_location("precond_old", a.old)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)

    new = precond.SlotCorrection

    def compiled(cls):
        precond.SlotCorrection = cls  # slot_correction builds from this name
        try:  # the scene, commands and scan of ab_floor_cost.py (one source)
            return compiled_step(a.friction_model, a.copies, a.steps)[:3]
        finally:
            precond.SlotCorrection = new

    progs = {"old": compiled(old.SlotCorrection), "new": compiled(new)}
    state, controls = progs["new"][1:]
    fs = {k: v[0] for k, v in progs.items()}
    b = a.copies
    outs = {k: f(state, controls) for k, f in fs.items()}
    print("largest |x_new − x_old| (mm):", float(jnp.max(jnp.abs(outs["new"].x - outs["old"].x))))
    times = {k: [] for k in fs}
    for _ in range(a.rounds):
        for k, f in fs.items():
            t0 = time.perf_counter()
            f(state, controls).x.block_until_ready()
            times[k].append(1e6 * (time.perf_counter() - t0) / a.steps / b)
    for k in fs:
        print(f"{a.friction_model} floor, {b} copies, {k}: median {np.median(times[k]):.1f} µs "
              f"per copy-step (rounds {np.round(times[k]).astype(int).tolist()})")


if __name__ == "__main__":
    main()
