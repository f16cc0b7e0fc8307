"""The robot's step with ``SimConfig(element_kernel="fused")`` (the corotational element's
products as one C++ pass, :mod:`tripod.fem.fused`; the default ``"auto"`` where it builds)
against ``element_kernel="xla"``, timed alternately in one process (issue #17).

Variants are ``ab_floor_cost.py``'s (``free``, ``smooth``, ...), each also run as
``<variant>+fused``. Prints and writes the median µs per copy-step, each variant's ratio to
the free robot with the same kernel, the fused step's ratio to the XLA one, and the largest
difference of the final node positions from the XLA step (round-off, grown by 8 steps of
random commands)::

    python experiments/fused_step.py --copies 1024 --variants free smooth

``--accuracy`` instead runs ``experiments/iteration_accuracy.py``'s scenes (one copy, the
committed 0° gait, the free robot 1 s and the smooth floor 10 s) with the fused kernel at
4 CG iterations, and compares them with the XLA kernel's step at 4 and at 40 iterations::

    python experiments/fused_step.py --accuracy --out experiments/bench/fused-kernel/accuracy.json
"""

from __future__ import annotations

import iteration_accuracy as ia
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import ab_parser, compiled_step, parse_ab_args, time_rounds, write_result

from tripod.fem import fused


def accuracy(steps: int = 1000) -> dict:
    """The fused step's trajectories against the XLA kernel's ("library", 4 and 40 CG
    iterations): the worst first-second deviation of the platform and the leg tips as a
    share of their travel, per scene (``iteration_accuracy.compare``)."""
    res = {}
    for scene in ("free", "smooth"):
        model = ia.SCENES[scene]
        n = steps if model else 100
        lib4, lib40 = (ia.trajectory(model, cg, n, element_kernel="xla")[0] for cg in (4, 40))
        fused4, residual = ia.trajectory(model, 4, n, element_kernel="fused")
        res[scene] = {}
        for name, (traj, ref) in {"fused 4 vs library 4": (fused4, lib4),
                                  "fused 4 vs library 40": (fused4, lib40),
                                  "library 4 vs library 40": (lib4, lib40)}.items():
            cmp = ia.compare(traj, ref, 100)
            res[scene][name] = dict(first_second=cmp, worst_share_pct=max(
                v["share_pct"] for v in cmp.values()))
            print(f"{scene:<7} {name:<24} first second worst "
                  f"{res[scene][name]['worst_share_pct']:.3f} % of travel", flush=True)
        res[scene]["fused_residual_median"] = float(np.median(residual))
        res[scene]["fused_residual_max"] = float(residual.max())
    return res


def main(argv=None) -> dict:
    p = ab_parser(__doc__, ["free", "smooth"])
    p.add_argument("--accuracy", action="store_true",
                   help="compare trajectories instead of timing (see above)")
    a = parse_ab_args(p, argv)
    try:
        fused.load()
    except fused.FusedKernelError as e:
        p.error(str(e))
    if a.accuracy:
        res = accuracy()
        write_result(a.out, res)
        return res
    fns = {}
    for v in a.variants:
        fns[v] = compiled_step(v, a.copies, a.steps, element_kernel="xla")
        fns[v + "+fused"] = compiled_step(v, a.copies, a.steps, element_kernel="fused")
    diffs = {}
    for v in a.variants:
        (f0, s0, c0, _), (f1, s1, c1, _) = fns[v], fns[v + "+fused"]
        diffs[v] = float(jnp.max(jnp.abs(f0(s0, c0).x - f1(s1, c1).x)))
    times = time_rounds(fns, a.rounds, a.steps, a.copies)
    med = {k: float(np.median(t)) for k, t in times.items()}
    free = {"": med.get("free"), "+fused": med.get("free+fused")}
    res = dict(copies=a.copies, steps=a.steps, rounds=a.rounds, variants={})
    for k in fns:
        base, kind = (k[:-6], "+fused") if k.endswith("+fused") else (k, "")
        row = dict(us_per_copy_step_median=round(med[k], 1),
                   rounds=[round(t, 1) for t in times[k]],
                   env_steps_per_s=round(1e6 / med[k]),
                   ratio_to_free=None if not free[kind] else round(med[k] / free[kind], 3),
                   residual_max=fns[k][3][0], residual_median=fns[k][3][1])
        if kind:
            row["ratio_to_library"] = round(med[k] / med[base], 3)
            row["max_position_difference_mm"] = diffs[base]
        res["variants"][k] = row
        extra = (f"  ÷ library {row['ratio_to_library']:.3f}  |Δx| {diffs[base]:.1e} mm"
                 if kind else "")
        ratio = "" if row["ratio_to_free"] is None else f"  ÷ free {row['ratio_to_free']:.3f}"
        print(f"{a.copies} copies  {k:<14} median {med[k]:7.1f} µs per copy-step "
              f"({row['env_steps_per_s']:,} env-steps/s){ratio}{extra}", flush=True)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
