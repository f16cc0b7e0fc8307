"""Where the robot's step spends its time: XLA ops ranked by time per copy-step.

Runs the jitted ``step_batch`` of the full robot scene (floor, contact, cables) under the JAX
profiler and sums the duration of every XLA op (fusion, dot, Cholesky, …) over a few steps,
with its output shape, from the compiled HLO. This is how the contact step was taken from
2,455 to ~1,370 µs per copy-step at 256 copies on the 2-core CPU (see README, Performance).
Ops of the two CG loops appear once per iteration (``n``); XLA CPU runs some ops concurrently,
so the op times add up to more than the wall time. With one step per call (``--scan 1``, the
default) each call maps XLA's large buffers afresh, so the op that first writes a buffer
carries its page faults (≈ 60,000 per step at 1,024 copies); ``--scan 10`` runs ten steps
per call as one ``lax.scan``, as the bench does, which amortises them.

    python experiments/profile_step.py --copies 256 --top 40
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem.types import TANGENTS

#: ``jax.named_scope`` names in the solver (tripod.fem)
SCOPES = ("layout", "rotations", "node_frames", "forces", "cable_geometry", "contact",
          "slot_factor", "slot_correction", "cable_columns", "cg", "rigid_balance")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=256)
    p.add_argument("--steps", type=int, default=3, help="profiled steps")
    p.add_argument("--top", type=int, default=40, help="ops to list")
    p.add_argument("--mesh", default="tripod_coarse")
    p.add_argument("--cg-iters", type=int, default=None, help="override the scene's CG iterations")
    p.add_argument("--friction-model", default=None,
                   help="Floor.friction_model (default: the scene's)")
    p.add_argument("--no-floor", action="store_true",
                   help="the free robot (no floor; as the bench's, no actuator force limit "
                        "unless --max-cable-tension gives one)")
    p.add_argument("--roaming-slots", type=int, default=None,
                   help="preconditioner slots off the feet (default: the scene's)")
    p.add_argument("--roaming-share", type=float, default=None,
                   help="share of the copies that get the roaming slots (default: the scene's)")
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="actuator force limit (mN; 0 = none; default: the scene's on the "
                        "floor, none for --no-floor)")
    p.add_argument("--tangent", default=None, choices=list(TANGENTS),
                   help="SimConfig.tangent (default: the scene's, element)")
    p.add_argument("--random-commands", action="store_true",
                   help="new uniform 0..25 mm commands every step, as the bench's (default: "
                        "one command held, which the cables reach and keep)")
    p.add_argument("--scan", type=int, default=1,
                   help="steps per call, as one lax.scan (the bench runs 50): the per-call "
                        "page faults of the buffers spread over them (default 1)")
    p.add_argument("--hlo", default=None,
                   help="also write the compiled program's HLO text to this file (to read a "
                        "listed op's fusion)")
    a = p.parse_args(argv)

    from tripod import fem
    from tripod.robot.scenes import STUDY_FLOOR, robot_config, study_floor, tripod_scene

    cfg = robot_config(a.friction_model)
    if a.cg_iters is not None:
        cfg = cfg.replace(cg_iters=a.cg_iters)
    if a.tangent is not None:
        cfg = cfg.replace(tangent=a.tangent)
    if a.max_cable_tension is not None:
        cfg = cfg.replace(max_cable_tension=a.max_cable_tension or None)
    elif a.no_floor:  # the bench's free robot: with the scene's limit its conditional
        # re-solve ran a second CG loop in most steps of the same command
        cfg = cfg.replace(max_cable_tension=None)
    floor = STUDY_FLOOR if a.friction_model is None else study_floor(model=a.friction_model)
    if a.no_floor:
        floor = None
    sc = tripod_scene(a.mesh, dtype=jnp.float32, config=cfg, floor=floor,
                      roaming_slots=a.roaming_slots, roaming_share=a.roaming_share)
    b = a.copies
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), sc.settled)
    rng = np.random.default_rng(0)
    k = a.scan
    us = jnp.asarray(rng.uniform(0, 25, (2 * a.steps + 1 if a.random_commands else 1, k, b,
                                         sc.body.n_cables)), jnp.float32)
    u = us[0]

    def run(s, u):  # u (k, B, C)
        return jax.lax.scan(lambda s, u: (fem.step_batch(sc.body, sc.params, s, u), None),
                            s, u)[0]

    step = jax.jit(run)
    out = step(state, u)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for i in range(a.steps):
        out = step(out, us[(1 + i) % len(us)])
    jax.block_until_ready(out)
    wall = (time.perf_counter() - t0) / (a.steps * k)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        for i in range(a.steps):
            out = step(out, us[(1 + a.steps + i) % len(us)])
        jax.block_until_ready(out)
        jax.profiler.stop_trace()
        trace = next(Path(tmp).rglob("*.trace.json.gz"))
        events = json.load(gzip.open(trace))["traceEvents"]
    hlo = step.lower(state, u).compile().as_text()
    if a.hlo:
        Path(a.hlo).write_text(hlo)
    shapes = {m.group(1): m.group(2) for m in re.finditer(r"^\s*(?:ROOT )?%(\S+) = (\S+) ",
                                                          hlo, re.M)}
    names = {m.group(1): m.group(2) for m in re.finditer(
        r"^\s*(?:ROOT )?%(\S+) = .*?op_name=\"([^\"]*)\"", hlo, re.M)}
    dur, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in shapes:
            dur[e["name"]] += e["dur"]
            count[e["name"]] += 1
    scale = 1.0 / (a.steps * k * b)  # µs per copy-step
    print(f"{a.mesh}, {b} copies: wall {1e6 * wall / b:.0f} µs per copy-step; op time "
          f"{sum(dur.values()) * scale:.0f} µs (ops overlap)")
    by_scope = collections.Counter()
    for name, d in dur.items():  # innermost named scope of the solver (jax.named_scope)
        path = names.get(name, "").split("/")
        by_scope[next((p for p in reversed(path) if p in SCOPES), "other")] += d
    print("by solver part (named scopes; 'cg' = the CG loops less what is listed apart):")
    for part, d in by_scope.most_common():
        print(f"{d * scale:8.1f} µs  {part}")
    print("top ops:")
    for name, d in dur.most_common(a.top):
        print(f"{d * scale:8.1f} µs  n={count[name] // (a.steps * k):2d}  {name:34s} "
              f"{shapes[name]}  "
              f"{'/'.join(p for p in names.get(name, '').split('/') if p in SCOPES)}")


if __name__ == "__main__":
    main()
