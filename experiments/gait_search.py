"""Batched cross-entropy search of the scripted gait's parameters for one travel direction.

Every generation simulates ``--pop`` gait candidates at once (one robot copy each, the full
contact scene) for ``--steps`` steps and keeps the best fifth. Score: distance travelled along
the direction, minus the sideways drift, with a large penalty when |roll| or |pitch| passes
35°. Writes the best parameters (a :class:`tripod.robot.gait.GaitParams`) to JSON::

    python experiments/gait_search.py --direction 90 --out tripod/robot/gaits/dir090.json

Several directions search together in one batch (``--pop`` robots each), optionally warm-started
from the committed gaits and scored over the full 1,000 steps the check uses::

    python experiments/gait_search.py --direction 0 90 180 270 --steps 1000 --warm \
        --out-dir tripod/robot/gaits

``--robust R`` scores every candidate by the worst of R copies with friction spread ±2.5 %
(walking is sensitive to small changes; the committed gaits came from ``--robust 2``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.gait import GaitParams, gait_commands, tuned_gait
from tripod.robot.scenes import robot_config, study_floor, tripod_scene

#: searched parameters and their ranges
SPACE = {"amplitude": (2.0, 15.0), "lift": (0.0, 25.0), "bend_offset_deg": (-180.0, 180.0),
         "lift_steps": (1.0, 10.0), "place_steps": (5.0, 30.0), "push_steps": (5.0, 40.0),
         "order": (0.0, 3.0)}


def to_params(direction, z) -> GaitParams:
    kw = dict(zip(SPACE, z, strict=True))
    return GaitParams(direction_deg=direction, amplitude=float(kw["amplitude"]),
                      lift=float(kw["lift"]), bend_offset_deg=float(kw["bend_offset_deg"]),
                      lift_steps=int(round(kw["lift_steps"])),
                      place_steps=int(round(kw["place_steps"])),
                      push_steps=int(round(kw["push_steps"])),
                      leg_order=("lead", "trail", "fixed")[min(int(kw["order"]), 2)])


def to_vector(gp: GaitParams) -> np.ndarray:
    order = {"lead": 0.5, "trail": 1.5, "fixed": 2.5}[gp.leg_order]
    return np.array([gp.amplitude, gp.lift, gp.bend_offset_deg, gp.lift_steps,
                     gp.place_steps, gp.push_steps, order], float)


def search_many(directions, pop=24, generations=6, steps=1000, seed=0, warm=False, passes=2,
                robust=1, spread=0.05, model=None, tension="scene"):
    """CEM for several directions in one batch (``pop`` candidates per direction per
    generation). With ``robust`` = R > 1 every candidate runs on R copies whose friction μ
    spans ±``spread``/2 around the study's, and scores its worst copy. Returns, per
    direction, (best score, best GaitParams, history). ``model``: the floor's friction model
    (default: by ``passes``); ``tension``: the cables' force limit (mN, None = unbounded,
    ``"scene"``: the scene's for the model)."""
    floor = study_floor(passes, model)
    cfg = robot_config(floor.friction_model)
    if tension != "scene":
        cfg = cfg.replace(max_cable_tension=tension)
    sc = tripod_scene(config=cfg, floor=floor, dtype=jnp.float32)
    body, s0 = sc.body, sc.settled
    p0 = np.asarray(sc.pose(s0.x).position)
    nd = len(directions)
    lo, hi = (np.array([v[i] for v in SPACE.values()]) for i in (0, 1))
    rng = np.random.default_rng(seed)
    mean = np.stack([to_vector(tuned_gait(d)) if warm else (lo + hi) / 2 for d in directions])
    std = np.tile((hi - lo) / (6 if warm else 3), (nd, 1))
    nr = max(int(robust), 1)
    scale = np.ones(1) if nr == 1 else 1.0 + spread * (np.linspace(0, 1, nr) - 0.5)
    params = sc.params.replace(friction=jnp.asarray(
        np.tile(scale, nd * pop) * float(sc.params.friction), jnp.float32))
    sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nd * pop * nr,) + x.shape), s0)
    run = jax.jit(lambda s, u: fem.rollout(body, params, s, u, batched=True,
                                           save_every=10))
    best = [(-np.inf, None) for _ in directions]
    history = [[] for _ in directions]
    for g in range(generations):
        t0 = time.perf_counter()
        z = np.clip(mean[:, None] + std[:, None] * rng.standard_normal((nd, pop, len(SPACE))),
                    lo, hi)
        if g == 0 and warm:
            z[:, 0] = mean  # keep the committed gait in the first generation
        gps = [[to_params(d, zi) for zi in z[j]] for j, d in enumerate(directions)]
        u = np.stack([gait_commands(body.cable_names, steps, gp) for row in gps for gp in row],
                     1)
        u = np.repeat(u, nr, axis=1)  # candidate-major: the R copies of a candidate together
        _, traj = run(sb, jnp.asarray(u, jnp.float32))
        pose = sc.pose(traj.x)
        pos = (np.asarray(pose.position)[:, :, :2] - p0[:2]).reshape(-1, nd, pop, nr, 2)
        tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2)).reshape(
            nd, pop, nr)
        for j, d in enumerate(directions):
            r = np.deg2rad(d)
            fwd, side = np.array([np.cos(r), np.sin(r)]), np.array([-np.sin(r), np.cos(r)])
            score = pos[-1, j] @ fwd - 0.5 * np.abs(pos[-1, j] @ side) - 1000.0 * (
                tilt[j] > 35.0)
            score = np.where(np.isfinite(score), score, -1e9).min(axis=-1)  # worst copy
            elite = z[j][np.argsort(score)[-max(2, pop // 5):]]
            mean[j] = elite.mean(0)
            std[j] = np.maximum(elite.std(0), 0.05 * (hi - lo))
            i = int(np.argmax(score))
            if score[i] > best[j][0]:
                best[j] = (float(score[i]), gps[j][i])
            history[j].append({"generation": g, "best": float(score[i]),
                               "median": float(np.median(score)),
                               "s": time.perf_counter() - t0})
            print(f"dir {d:5.0f} gen {g}: best {score[i]:7.1f} (so far {best[j][0]:7.1f}) "
                  f"median {np.median(score):7.1f} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    return [(b[0], b[1], h) for b, h in zip(best, history, strict=True)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--direction", type=float, nargs="+", default=[0.0])
    p.add_argument("--warm", action="store_true", help="start from the committed gaits")
    p.add_argument("--out-dir", default=None, help="write dirNNN.json per direction here")
    p.add_argument("--passes", type=int, default=2,
                   help="contact solves per step (Floor); 1 = the lagged friction model")
    p.add_argument("--friction-model", default=None,
                   help="Floor.friction_model (default: by --passes)")
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="cable force limit (mN; 0 = unbounded, SOFA's); default: the scene's "
                        "for the friction model")
    p.add_argument("--robust", type=int, default=1,
                   help="score each candidate's worst of R copies with μ spread ±2.5 %%")
    p.add_argument("--pop", type=int, default=40)
    p.add_argument("--generations", type=int, default=5)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/gait_search.json")
    a = p.parse_args(argv)
    model = study_floor(a.passes, a.friction_model).friction_model
    tension = (robot_config(model).max_cable_tension if a.max_cable_tension is None
               else a.max_cable_tension or None)
    if len(a.direction) > 1 or a.out_dir or a.warm or a.friction_model:
        res = search_many(a.direction, a.pop, a.generations, a.steps, a.seed, a.warm,
                          a.passes, a.robust, model=a.friction_model, tension=tension)
        out_dir = Path(a.out_dir or "runs")
        out_dir.mkdir(parents=True, exist_ok=True)
        for d, (score, gp, hist) in zip(a.direction, res, strict=True):
            f = out_dir / f"dir{int(round(d)) % 360:03d}.json"
            f.write_text(json.dumps({"direction_deg": d, "score": score, "steps": a.steps,
                                     "passes": a.passes, "robust": a.robust,
                                     "friction_model": a.friction_model,
                                     "max_cable_tension_mN": tension,
                                     "params": dataclasses.asdict(gp), "history": hist},
                                    indent=1))
            print(f"dir {d}: best {score:.1f}: {gp} → {f}")
        return
    a.direction = a.direction[0]
    sc = tripod_scene(dtype=jnp.float32)
    body, s0 = sc.body, sc.settled
    p0 = np.asarray(sc.pose(s0.x).position)
    d = np.deg2rad(a.direction)
    fwd, side = np.array([np.cos(d), np.sin(d)]), np.array([-np.sin(d), np.cos(d)])
    lo, hi = (np.array([v[i] for v in SPACE.values()]) for i in (0, 1))
    rng = np.random.default_rng(a.seed)
    mean, std = (lo + hi) / 2, (hi - lo) / 3
    sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (a.pop,) + x.shape), s0)
    run = jax.jit(lambda s, u: fem.rollout(body, sc.params, s, u, batched=True,
                                           save_every=10))
    best = (-np.inf, None)
    history = []
    for g in range(a.generations):
        t0 = time.perf_counter()
        z = np.clip(mean + std * rng.standard_normal((a.pop, len(SPACE))), lo, hi)
        gps = [to_params(a.direction, zi) for zi in z]
        u = np.stack([gait_commands(body.cable_names, a.steps, gp) for gp in gps], 1)
        _, traj = run(sb, jnp.asarray(u, jnp.float32))
        pose = sc.pose(traj.x)
        pos = np.asarray(pose.position)[:, :, :2] - p0[:2]
        tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2))
        score = pos[-1] @ fwd - 0.5 * np.abs(pos[-1] @ side) - 1000.0 * (tilt > 35.0)
        score = np.where(np.isfinite(score), score, -1e9)
        elite = z[np.argsort(score)[-max(2, a.pop // 5):]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), 0.05 * (hi - lo))
        i = int(np.argmax(score))
        if score[i] > best[0]:
            best = (float(score[i]), gps[i])
        history.append({"generation": g, "best": float(score[i]), "median": float(np.median(
            score)), "s": time.perf_counter() - t0})
        print(f"gen {g}: best {score[i]:7.1f} median {np.median(score):7.1f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"direction_deg": a.direction, "score": best[0],
                               "steps": a.steps, "params": dataclasses.asdict(best[1]),
                               "history": history}, indent=1))
    print(f"best {best[0]:.1f}: {best[1]} → {out}")


if __name__ == "__main__":
    main()
