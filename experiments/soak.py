"""Soak test of the robot on the floor: many copies, random cable commands every step.

Issue #3: 1,024 copies × 1,000 steps of random commands (new uniform values in 0..25 mm every
step); no NaN or inf, no inverted element, bounded energy; report the time. Runs in chunks (a
progress bar), checks every saved state, writes JSON::

    python experiments/soak.py                                  # 1024 × 1000 (long on a CPU)
    python experiments/soak.py --copies 64 --steps 1000 --out experiments/soak-64.json
    python experiments/soak.py --max-cable-speed 0 --max-cable-tension 0   # SOFA's semantics
    python experiments/soak.py --friction-model smooth          # the one-solve smooth contact

Copies are counted one by one (non-finite, inverted, energy above ``--ke-limit``). With
``--dump FILE.npz`` the start state of the chunk in which each bad copy first went bad is
kept with that chunk's commands, so ``experiments/soak_replay.py`` can replay it alone.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from tripod import fem
from tripod.robot.scenes import STUDY_FLOOR, robot_config, study_floor, tripod_scene


def soak_scene(args: dict, config_overrides: dict | None = None, **scene_kw):
    """The soaked scene from the soak's arguments (``vars`` of its parser; also read back from
    its JSON by ``soak_replay.py``), with optional SimConfig and ``tripod_scene`` overrides."""
    model = args["friction_model"]
    cfg = robot_config(model).replace(
        cg_iters=args["cg_iters"], max_cable_speed=args["max_cable_speed"] or None,
        newton_iters=args["newton_iters"])
    if args["max_cable_tension"] is not None:
        cfg = cfg.replace(max_cable_tension=args["max_cable_tension"] or None)
    cfg = cfg.replace(**(config_overrides or {}))
    floor = STUDY_FLOOR if model is None else study_floor(model=model)
    return tripod_scene(args["mesh"], config=cfg, floor=floor, dtype=jnp.float32, **scene_kw)


def bad_steps(ok, det, ke, ke_limit: float):
    """Where a copy is bad (same shape as the inputs): non-finite, an inverted element, or
    kinetic energy (µJ) above ``ke_limit``."""
    return (~ok) | (det <= 0) | (ke > ke_limit)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--chunk", type=int, default=50, help="steps per compiled chunk")
    p.add_argument("--mesh", default="tripod_coarse")
    p.add_argument("--max-cable-speed", type=float, default=500.0,
                   help="mm/s; 0 = none (SOFA); default: the robot scene's")
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="mN; 0 = none (SOFA); default: the robot scene's for the friction model")
    p.add_argument("--cg-iters", type=int, default=4)
    p.add_argument("--newton-iters", type=int, default=1)
    p.add_argument("--friction-model", default=None,
                   help="Floor.friction_model (default: the scene's, projected)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/soak.json")
    p.add_argument("--ke-limit", type=float, default=1.0e7,
                   help="kinetic energy (kg·mm²/s² = µJ) above which a copy counts as blown up")
    p.add_argument("--dump", default=None,
                   help="npz file for the bad copies' chunk-start states and commands")
    a = p.parse_args(argv)
    if a.steps % a.chunk:
        p.error("--steps must be a multiple of --chunk")
    sc = soak_scene(vars(a))
    body, params = sc.body, sc.params
    s = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (a.copies,) + x.shape), sc.settled)
    key = jax.random.PRNGKey(a.seed)

    def commands(key):
        return jax.random.uniform(key, (a.chunk, a.copies, body.n_cables), jnp.float32, 0.0,
                                  25.0)

    @jax.jit
    def chunk(s, key):
        def f(s, u):
            s = fem.step_batch(body, params, s, u)
            ok = jnp.all(jnp.isfinite(s.x), axis=(1, 2))
            det = fem.min_volume_ratio(body, s.x)
            ke = 0.5 * params.mass * jnp.sum(body.mass_w[None, :, None] * s.v**2, axis=(1, 2))
            return s, (ok, det, ke)

        return jax.lax.scan(f, s, commands(key))

    t0 = time.perf_counter()
    s, _ = chunk(s, key)  # compile + first chunk (repeated below, not counted twice)
    jax.block_until_ready(s.x)
    compile_s = time.perf_counter() - t0
    s = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (a.copies,) + x.shape),
                               sc.settled)
    bad_copies = np.zeros(a.copies, bool)
    copy_det = np.full(a.copies, np.inf)
    copy_ke = np.zeros(a.copies)
    first_bad = np.full(a.copies, -1)
    dumped = {}
    t0 = time.perf_counter()
    for i in tqdm(range(a.steps // a.chunk), desc=f"soak {a.copies} copies"):
        key, sub = jax.random.split(key)
        s0 = s
        s, (ok, det, ke) = chunk(s, sub)
        ok, det, ke = np.asarray(ok), np.asarray(det), np.asarray(ke)
        bad_copies |= ~ok.all(0)
        copy_det = np.minimum(copy_det, np.where(ok, det, np.inf).min(0))
        copy_ke = np.maximum(copy_ke, np.where(ok, ke, 0.0).max(0))
        bad_step = bad_steps(ok, det, ke, a.ke_limit)  # (chunk, copies)
        new = np.flatnonzero(bad_step.any(0) & (first_bad < 0))
        first_bad[new] = i * a.chunk + bad_step[:, new].argmax(0)
        if a.dump and new.size:
            u = np.asarray(commands(sub))[:, new]
            for j, c in enumerate(new):
                dumped[int(c)] = (i, jax.tree_util.tree_map(lambda z, c=c: np.asarray(z[c]), s0),
                                  u[:, j])
    min_det = float(copy_det.min())
    max_ke = float(copy_ke.max())
    wall = time.perf_counter() - t0
    pose = sc.pose(s.x)
    tilt = np.degrees(np.abs(np.asarray(pose.rpy[:, :2]))).max(1)
    res = {"machine": {"device": jax.devices()[0].device_kind, "host": platform.node()},
           "args": vars(a), "n_nodes": body.n_nodes, "n_tets": body.n_tets,
           "copies": a.copies, "steps": a.steps, "wall_s": wall, "compile_s": compile_s,
           "env_steps_per_s": a.copies * a.steps / wall,
           "copies_non_finite": int(bad_copies.sum()), "min_det_F": min_det,
           "inverted": bool(min_det <= 0), "max_kinetic_energy_uJ": max_ke,
           "copies_tilted_over_40deg_at_end": int((tilt > 40).sum()),
           "copies_inverted": int((copy_det <= 0).sum()),
           "copies_over_ke_limit": int((copy_ke > a.ke_limit).sum()),
           "bad_copies": {int(c): {"first_bad_step": int(first_bad[c]),
                                   "min_det_F": float(copy_det[c]),
                                   "max_kinetic_energy_uJ": float(copy_ke[c])}
                          for c in np.flatnonzero(first_bad >= 0)}}
    if a.dump:
        fields = {}
        for c, (i, st, u) in dumped.items():
            fields[f"c{c}_chunk"] = np.array(i)
            fields[f"c{c}_u"] = u
            for k, z in enumerate(jax.tree_util.tree_leaves(st)):  # State's leaves, in order
                fields[f"c{c}_leaf{k}"] = z
        Path(a.dump).parent.mkdir(parents=True, exist_ok=True)
        np.savez(a.dump, **fields)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
