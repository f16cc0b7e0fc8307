"""The fused element kernel under ``vmap``: one call of S·B copies (the fold, the library's)
against S sequential calls of B copies (``vmap_method="sequential"``) and the XLA kernel, on
the two programs that vmap the step: a plain ``jax.vmap(fem.step)`` of the robot and a
system-identification fit (the leg, 4 starts vmapped, its Jacobian columns vmapped inside).
One process, variants one after another per round (JSON)::

    python experiments/fused_vmap.py --copies 64 --rounds 3 --fit-iters 3 \
        --out experiments/bench/fused-kernel/vmap.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import write_result

from tripod import fem, sysid
from tripod.cli.sysid import run_fit
from tripod.fem import fused
from tripod.robot.scenes import tripod_scene

VARIANTS = ("xla", "fused-sequential", "fused")


@contextlib.contextmanager
def _use(variant):
    """Within the block, newly traced programs take ``variant``'s kernel: ``xla`` (resolve
    answers "xla"), ``fused-sequential`` (the bare call, ``vmap_method="sequential"``) or
    ``fused`` (the library's)."""
    with contextlib.ExitStack() as stack:
        if variant == "xla":
            stack.enter_context(mock.patch.object(fused, "resolve", lambda kernel: "xla"))
        elif variant == "fused-sequential":
            stack.enter_context(mock.patch.object(fused, "_batched_call", fused._ffi))
        yield


def plain_vmap_step(copies: int, steps: int, variant: str):
    """µs per copy-step of ``jit(vmap(step))`` of the robot, and its final positions."""
    sc = tripod_scene("tripod_coarse", config=fem.SimConfig(cg_iters=4), dtype=jnp.float32)
    s0 = fem.init_state(sc.body)
    s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), s0)
    u = jnp.asarray(np.random.default_rng(0).uniform(0, 10, (copies, 9)), jnp.float32)
    f = jax.jit(jax.vmap(lambda st, uu: fem.step(sc.body, sc.params, st, uu)))
    with _use(variant):  # traced and compiled here
        jax.block_until_ready(f(s, u))
    t = time.perf_counter()
    for _ in range(steps):
        s = f(s, u)
    jax.block_until_ready(s)
    return (time.perf_counter() - t) / (steps * copies) * 1e6, np.asarray(s.x)


def fit(data: Path, out: Path, iters: int, variant: str):
    """Wall and compile seconds of a 4-start leg fit of E and ν capped at ``iters``."""
    cfg = sysid.FitConfig(fit=("E", "nu"), init=dict(E=24000.0, nu=0.0822), starts=4,
                          max_iters=iters, check_every=iters)
    with _use(variant):
        run = run_fit(data, cfg, out=out, name=f"fit-{variant}", progress=False)
    s = json.loads((run / "fit.json").read_text())
    return s["seconds"], s["compile_seconds"], s["values"]["E"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=64)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--fit-iters", type=int, default=3, help="0: no fit")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--out", default="runs/fused_vmap.json")
    a = p.parse_args(argv)
    res = {"args": vars(a), "step_us_per_copy_step": {v: [] for v in a.variants}}
    finals = {}
    for _ in range(a.rounds):
        for v in a.variants:
            us, x = plain_vmap_step(a.copies, a.steps, v)
            res["step_us_per_copy_step"][v].append(round(us, 1))
            finals[v] = x
            print(f"vmap(step) {v:17s} {us:9.1f} µs per copy-step", flush=True)
    res["step_median"] = {v: float(np.median(r)) for v, r in res["step_us_per_copy_step"].items()}
    if "xla" in finals:
        res["final_x_max_diff_vs_xla_mm"] = {v: float(np.abs(x - finals["xla"]).max())
                                            for v, x in finals.items()}
    if a.fit_iters:
        with tempfile.TemporaryDirectory() as tmp:
            exp = sysid.generate("leg", "static", dict(E=8000.0, nu=0.15), rows=24, seed=0)
            data = sysid.save_experiment(exp, Path(tmp) / "leg.npz")
            res["fit"] = {}
            for v in a.variants:
                wall, comp, E = fit(data, Path(tmp) / "runs", a.fit_iters, v)
                res["fit"][v] = {"seconds": wall, "compile_seconds": comp, "E": E}
                print(f"fit {v:17s} {wall:7.1f} s (compile {comp:.1f} s), E {E:.1f}",
                      flush=True)
    write_result(a.out, res)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
