"""A program that sometimes never finishes on XLA CPU (jaxlib 0.10.2): a ``lax.scan`` whose
body calls ``fem.step_batch`` twice on the same state.

It compiles, is dispatched, and then ``block_until_ready`` waits forever with the process at
0 % CPU. The cause (gdb, 2026-12-25): both threads of XLA's intra-op pool sat in
``lapack_strsm_ffi`` → ``jax::ParallelBatchMap`` → ``BlockingCounter::Wait``: jaxlib's
batched LAPACK kernels split a batch into tasks on that same pool and wait for them on a pool
thread, so two such calls running at once on a 2-thread pool wait for each other forever
(the two independent steps here; at 4,096 copies every step program, whose cable and balance
solves were batched LU solves). Since then the fused step calls no LAPACK kernel (the cable
matrix and the contact slots are factored and solved by the C++ kernels, the balance's 3 × 3
inverse in closed form): 5 of 5 runs of this finished, against 1 of 2 on the tree before.
``--element-kernel xla`` keeps the LAPACK solves, to test XLA versions and flags against::

    timeout 60 python experiments/xla_hang_repro.py --copies 8
    timeout 60 python experiments/xla_hang_repro.py --copies 8 --element-kernel xla
    XLA_FLAGS=--xla_cpu_use_thunk_runtime=false timeout 60 python experiments/xla_hang_repro.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--element-kernel", default="auto", choices=("auto", "xla", "fused"))
    a = p.parse_args(argv)
    cfg = robot_config("smooth").replace(element_kernel=a.element_kernel)
    sc = tripod_scene("tripod_coarse", floor=study_floor(1, "smooth"), dtype=jnp.float32,
                      config=cfg)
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
