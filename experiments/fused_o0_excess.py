"""Open finding: at LLVM -O0 the fused element kernel's rollout reports a friction excess up
to 1e-4 off the one its own contact forces give (the XLA kernel: 1.5e-7; both at the default
level: < 1e-7). The smooth-contact robot, legs jerked 0 ↔ 25 mm on alternate steps
(``tests/fem/test_diagnostics.py``'s case), 10 steps, each kernel compiled at the default level
and at ``xla_backend_optimization_level`` 0 (what the suite's ``compile_bound`` tests use)::

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false taskset -c 1 \
        python experiments/fused_o0_excess.py --out experiments/bench/fused-kernel/o0-excess.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


def beyond_cone(contact, mu):
    """Σ max(0, |f_t| − μ fₙ) / Σ |f_t| per step of contact forces (…, N, 3), float64."""
    f = np.asarray(contact, np.float64)
    fn, ft = f[..., 2], np.linalg.norm(f[..., :2], axis=-1)
    return np.maximum(ft - mu * np.maximum(fn, 0.0), 0.0).sum(-1) / ft.sum(-1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/fused_o0_excess.json")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as the suite (the scene is float32)
    u = jnp.zeros((10, 9), jnp.float32).at[::2, :3].set(25.0).at[1::2, 3:6].set(25.0)
    rows = []
    for kernel in ("fused", "xla"):
        cfg = robot_config("smooth").replace(element_kernel=kernel)
        sc = tripod_scene("tripod_coarse", config=cfg, floor=study_floor(model="smooth"),
                          dtype=jnp.float32)
        args = (sc.body, sc.params, sc.settled, u)
        for level in (None, 0):
            lowered = jax.jit(lambda *x: fem.rollout(*x)).lower(*args)
            opts = None if level is None else {"xla_backend_optimization_level": level}
            _, traj = lowered.compile(opts)(*args)
            got = np.asarray(traj.diag.friction_excess)
            gap = np.abs(got - beyond_cone(traj.contact, float(sc.params.friction)))
            rows.append({"kernel": kernel, "llvm_level": "default" if level is None else level,
                         "max_gap": float(gap.max()), "step": int(gap.argmax())})
            print(json.dumps(rows[-1]), flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
