"""A program that sometimes never finishes on XLA CPU (jaxlib 0.10.2): a ``lax.scan`` whose
body calls ``fem.step_batch`` twice on the same state.

It compiles, is dispatched, and then ``block_until_ready`` waits forever with the process at
0 % CPU. Not a library code path (every shipped program calls the step once per scan body);
kept to test XLA versions and flags against. Prints ``done`` when the run finished::

    timeout 60 python experiments/xla_hang_repro.py --copies 8
    XLA_FLAGS=--xla_cpu_use_thunk_runtime=false timeout 60 python experiments/xla_hang_repro.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import study_floor, tripod_scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--steps", type=int, default=5)
    a = p.parse_args(argv)
    sc = tripod_scene("tripod_coarse", floor=study_floor(1, "smooth"), dtype=jnp.float32)
    body, params = sc.body, sc.params
    s0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (a.copies,) + x.shape),
                                sc.settled)
    u = jnp.asarray(np.random.default_rng(0).uniform(0, 25, (a.steps, a.copies,
                                                             body.n_cables)), jnp.float32)

    @jax.jit
    def run(s, us):
        def f(s, u):
            first = fem.step_batch(body, params, s, u)
            second = fem.step_batch(body, params, s, 0.5 * u)
            return first, jnp.max(jnp.abs(first.x - second.x))

        return jax.lax.scan(f, s, us)

    t0 = time.time()
    out = run(s0, u)
    print(f"dispatched after {time.time() - t0:.1f} s", flush=True)
    jax.block_until_ready(out)
    print(f"done after {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
