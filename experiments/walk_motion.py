"""How a walking policy moves: feet slip and lift, platform speed and contact forces over the
study's 50-goal protocol.

The study's success test looks only at the platform (within 20 mm of the goal), so a policy
can reach its goals by walking (feet placed, lifted, slid a little each cycle) or by a lunge
(the legs bent toward the goal at once, the feet dragged). This script tells them apart.
For each policy (a run folder or a checkpoint) it runs the 50 goals exactly as
``python -m tripod.eval`` does (the run's own env config, deterministic policy, episodes end
at success, a fall or 1,000 physics steps). Up to each episode's end it records, per episode:

- ``steps``: physics steps to the end (the protocol's);
- ``peak_speed_mm_s``: the platform's largest planar speed over one action;
- ``mean_speed_mm_s``: planar distance covered / time;
- ``foot_slip_mm``: the largest horizontal displacement of a foot (the centroid of a leg's
  tip nodes) from its start;
- ``foot_lift_mm``: the largest rise of a foot's lowest tip node above its start height;
- ``peak_tilt_deg``: the largest platform roll or pitch;
- ``peak_normal_x_weight``: the largest total floor normal force over the robot's weight;
- ``beyond_cone``: the part of the episode's friction impulse (Σ over physics steps and
  nodes of |f_t|) outside each node's Coulomb cone at that step's own normal force,
  Σ max(0, |f_t| − μ fₙ) / Σ |f_t| (0 for the projected contact, which enforces the cone);
- ``beyond_lagged_cone``: the part outside even the cone of the step's lagged load (the
  smooth contact's friction uses the penalty at the start of the step, f(d̃)):
  Σ max(0, |f_t| − μ max(fₙ, f(d̃))) / Σ |f_t|. The difference to ``beyond_cone`` is grip
  from a load that fell within the step (a foot unloading); this part comes from the
  friction's linearisation at the start-of-step slip (a slip that speeds up in the step);
- ``peak_kinetic_mJ``: the largest kinetic energy (mJ).

Forces, velocities and the kinetic energy are those of the last physics step of each action;
the cone measures sum every physics step (each action is stepped a second time for them, with
the env's own physics step, from the same state). The JSON also gives the cone measures
pooled over all episodes.

Usage::

    python experiments/walk_motion.py runs/raw-smooth-1003k runs/raw-smooth \
        policies/tripod_walk_raw --out experiments/train/raw/smooth/walk-motion.json
    python experiments/walk_motion.py runs/raw-smooth-1003k --env-set \
        friction_model=projected --out experiments/train/raw/smooth/walk-motion-projected.json

Writes a JSON with, per policy, the medians and maxima over the episodes and every episode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import envs
from tripod.cli.common import key_values
from tripod.fem import contact as con
from tripod.train.checkpoints import latest_checkpoint, load_policy
from tripod.train.evaluate import control_steps, protocol_env_config

KEYS = ("steps", "peak_speed_mm_s", "mean_speed_mm_s", "foot_slip_mm", "foot_lift_mm",
        "peak_tilt_deg", "peak_normal_x_weight", "beyond_cone", "beyond_lagged_cone",
        "peak_kinetic_mJ")


def _cone(env, params, ps, u):
    """One physics step from ``ps`` under commands ``u``: the next state and the step's
    friction sums (kg·mm/s²) Σ|f_t|, the part beyond the cone of its own normal force, and
    the part beyond the cone of the lagged start-of-step load."""
    floor, h = env.scene.body.config.floor, env.scene.body.config.dt
    n = jnp.asarray(floor.normal)
    mu = params.friction
    gap, vn = ps.x @ n - floor.level, ps.v @ n
    eps = floor.slip_speed
    approach = 0.5 * (jnp.sqrt(vn * vn + eps * eps) - vn - eps)  # as contact.smooth_terms
    lagged, _ = con.penalty_force(
        floor, jnp.maximum(h * approach - gap, 0.0) * env.scene.body.contact_mask)
    ns = env._step(params, ps, u)
    fn = ns.contact @ n
    ft = jnp.linalg.norm(ns.contact - fn[:, None] * n, axis=-1)
    fn = jnp.maximum(fn, 0.0)
    return ns, jnp.stack([ft.sum(), jnp.maximum(ft - mu * fn, 0.0).sum(),
                          jnp.maximum(ft - mu * jnp.maximum(fn, lagged), 0.0).sum()])


def _rollout(env, policy, s0, n: int):
    """Per action (n, B, …): platform position (3), roll and pitch (2), the three feet's
    centroids (3, 3) and lowest heights (3), total normal and tangential floor force, kinetic
    energy (kg mm²/s²), done; episodes that ended stay frozen (as the protocol's)."""
    body = env.scene.body
    tips = jnp.stack([jnp.asarray(body.node_sets[f"leg{i}_tip"]) for i in range(3)])
    mass = body.mass_w * env.scene.params.mass  # (N,) kg
    key = jax.random.PRNGKey(0)

    def record(ps):
        pose = env.pose(ps)
        feet = ps.x[tips]  # (3, 8, 3)
        return dict(pos=pose.position, tilt=pose.rpy[:2], feet=feet.mean(1),
                    feet_low=feet[..., 2].min(1), fn=ps.contact[:, 2].sum(),
                    ke=0.5 * jnp.sum(mass[:, None] * ps.v ** 2))

    def cone(st, a):  # the action's physics steps again, for the friction sums
        u, params = env.commands(a, st.info), st.info["params"]
        _, sums = jax.lax.scan(lambda ps, _: _cone(env, params, ps, u), st.pipeline_state,
                               None, length=env.config.control_steps)
        return sums.sum(0)

    def one(s, _):
        a, _ = policy(s.obs, key)
        ns = jax.vmap(env.step)(s, a)
        sums = jax.vmap(cone)(s, a) * (1.0 - s.done)[:, None]
        ns = jax.tree_util.tree_map(
            lambda new, old: jnp.where(
                jnp.reshape(s.done, s.done.shape + (1,) * (new.ndim - 1)) > 0, old, new), ns, s)
        return ns, dict(jax.vmap(record)(ns.pipeline_state), done=ns.done,
                        success=ns.metrics["success"], friction=sums)

    s, out = jax.jit(lambda s: jax.lax.scan(one, s, None, length=n))(s0)
    return jax.tree_util.tree_map(np.asarray, out), jax.tree_util.tree_map(
        np.asarray, jax.vmap(record)(s0.pipeline_state))


def motion(run: str, n_goals: int = 50, seed: int = 0, max_steps: int = 1000,
           env_overrides: dict | None = None) -> dict:
    """The quantities of the module docstring for one policy on the study's goals
    (``env_overrides`` on the run's env config, e.g. another friction model)."""
    ckpt = latest_checkpoint(run)
    policy, rc = load_policy(ckpt)
    cfg = protocol_env_config(rc["env"], rc["env_config"], env_overrides)
    env = envs.make(rc["env"], cfg)
    k = control_steps(env)
    dt = env.scene.body.config.dt * k
    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n_goals))
    r, r0 = _rollout(env, jax.jit(policy), s0, -(-max_steps // k))
    weight = float(np.sum(env.scene.body.mass_w * env.scene.params.mass)) * 9810.0
    T = len(r["done"])
    first = np.where(r["done"].max(0) > 0, np.argmax(r["done"] > 0, axis=0) + 1, T)
    fr = r["friction"].sum(0)  # (B, 3) the episodes' friction sums
    episodes = []
    for b in range(n_goals):
        t1 = int(first[b])
        sl = {key: np.concatenate([r0[key][b][None], v[:t1, b]]) for key, v in r.items()
              if key in r0}
        steps = np.linalg.norm(np.diff(sl["pos"][:, :2], axis=0), axis=-1)
        slip = np.linalg.norm(sl["feet"][:, :, :2] - sl["feet"][:1, :, :2], axis=-1)
        episodes.append(dict(
            goal=np.asarray(s0.info["goal"][b]).tolist(),
            success=bool(r["success"][:t1, b].max() > 0), steps=t1 * k,
            peak_speed_mm_s=float(steps.max() / dt),
            mean_speed_mm_s=float(steps.sum() / (t1 * dt)),
            foot_slip_mm=float(slip.max()),
            foot_lift_mm=float((sl["feet_low"] - sl["feet_low"][:1]).max()),
            peak_tilt_deg=float(np.rad2deg(np.abs(sl["tilt"]).max())),
            peak_normal_x_weight=float(sl["fn"].max() / weight),
            beyond_cone=float(fr[b, 1] / max(fr[b, 0], 1e-9)),
            beyond_lagged_cone=float(fr[b, 2] / max(fr[b, 0], 1e-9)),
            peak_kinetic_mJ=float(sl["ke"].max() * 1e-3)))  # kg mm²/s² = µJ
    out = dict(run=str(run), checkpoint=str(ckpt), env_config=cfg, control_steps=k,
               weight_N=weight * 1e-3,
               success_rate=float(np.mean([e["success"] for e in episodes])),
               pooled_beyond_cone=float(fr[:, 1].sum() / fr[:, 0].sum()),
               pooled_beyond_lagged_cone=float(fr[:, 2].sum() / fr[:, 0].sum()))
    for key in KEYS:
        vals = np.array([e[key] for e in episodes], float)
        out[f"median_{key}"] = float(np.median(vals))
        out[f"max_{key}"] = float(np.max(vals))
    out["episodes"] = episodes
    return out


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run folders or checkpoints")
    p.add_argument("--goals", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-set", nargs="*", default=[],
                   help="env config overrides KEY=VALUE for every policy (values as JSON)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    over = key_values(a.env_set, "--env-set", cast=_value)
    res = []
    for run in a.runs:
        res.append(motion(run, a.goals, a.seed, env_overrides=over))
        r = res[-1]
        print(f"{run}: success {r['success_rate']:.0%}; pooled beyond cone "
              f"{r['pooled_beyond_cone']:.3f} (lagged {r['pooled_beyond_lagged_cone']:.3f}); "
              "median / max: " + ", ".join(
            f"{k} {r[f'median_{k}']:.3g} / {r[f'max_{k}']:.3g}" for k in KEYS), flush=True)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
