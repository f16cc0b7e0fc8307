"""Compile and run time of the robot's rollout, its gradient and its forward-mode JVP under
the XLA flags of the environment: how a compiler flag trades compile time against run time.

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false taskset -c 1 \
        python experiments/compile_flags.py --options '{"xla_backend_optimization_level": 0}'

Prints one JSON line: for each program, [compile s, run ms]. ``--options`` are per-program
``compiler_options`` (JSON) on top of ``XLA_FLAGS``. Pin each run to one core, as the suite's
workers are, and compare variants run at the same time on the two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp

from tripod import fem
from tripod.robot.scenes import study_floor, tripod_scene


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--friction-model", default="projected")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--options", default="{}", help="compiler_options as JSON")
    a = ap.parse_args(argv)
    opts = json.loads(a.options)
    sc = tripod_scene("tripod_coarse", floor=study_floor(model=a.friction_model),
                      dtype=jnp.float32)
    body, params, s0 = sc.body, sc.params, sc.settled
    u = jnp.full((a.steps, body.n_cables), 5.0, jnp.float32)

    def forward(u):
        return fem.rollout(body, params, s0, u)[0].x

    programs = {
        "forward": forward,
        "gradient": jax.grad(lambda u: jnp.sum(forward(u)[:, 2])),
        "jvp": lambda u: jax.jvp(forward, (u,), (jnp.ones_like(u),))[1],
    }
    out = dict(xla_flags=os.environ.get("XLA_FLAGS", ""), options=opts, steps=a.steps)
    for name, f in programs.items():
        t = time.perf_counter()
        compiled = jax.jit(f, compiler_options=opts or None).lower(u).compile()
        compile_s = time.perf_counter() - t
        jax.block_until_ready(compiled(u))
        t = time.perf_counter()
        for _ in range(3):
            jax.block_until_ready(compiled(u))
        out[name] = [round(compile_s, 2), round((time.perf_counter() - t) / 3 * 1e3, 1)]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
