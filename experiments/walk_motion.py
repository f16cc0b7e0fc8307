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
- ``peak_friction_ratio``: the largest ratio of the total tangential to the total normal
  floor force (μ = 5 bounds it where every contact slides one way);
- ``beyond_cone``: the part of the episode's friction impulse (Σ over actions and nodes of
  |f_t|) that lies outside each node's Coulomb cone at that step's own normal force,
  Σ max(0, |f_t| − μ f_n) / Σ |f_t|: friction with a lagged normal force exceeds the cone
  where the load falls within a step (a foot lifting off);
- ``peak_kinetic_mJ``: the largest kinetic energy (mJ).

Forces and velocities are those of the last physics step of each action.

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
from tripod.train.checkpoints import latest_checkpoint, load_policy
from tripod.train.evaluate import control_steps, protocol_env_config

KEYS = ("steps", "peak_speed_mm_s", "mean_speed_mm_s", "foot_slip_mm", "foot_lift_mm",
        "peak_tilt_deg", "peak_normal_x_weight", "peak_friction_ratio", "beyond_cone",
        "peak_kinetic_mJ")


def _rollout(env, policy, s0, n: int):
    """Per action (n, B, …): platform position (3), roll and pitch (2), the three feet's
    centroids (3, 3) and lowest heights (3), total normal and tangential floor force, kinetic
    energy (kg mm²/s²), done; episodes that ended stay frozen (as the protocol's)."""
    body = env.scene.body
    tips = jnp.stack([jnp.asarray(body.node_sets[f"leg{i}_tip"]) for i in range(3)])
    mass = body.mass_w * env.scene.params.mass  # (N,) kg
    mu = env.scene.params.friction
    key = jax.random.PRNGKey(0)

    def record(ps):
        pose = env.pose(ps)
        feet = ps.x[tips]  # (3, 8, 3)
        f = ps.contact
        ft = jnp.linalg.norm(f[:, :2], axis=-1)  # (N,)
        return dict(pos=pose.position, tilt=pose.rpy[:2], feet=feet.mean(1),
                    feet_low=feet[..., 2].min(1), fn=f[:, 2].sum(),
                    ft=jnp.linalg.norm(f[:, :2].sum(0)), ft_abs=ft.sum(),
                    excess=jnp.maximum(ft - mu * jnp.maximum(f[:, 2], 0.0), 0.0).sum(),
                    ke=0.5 * jnp.sum(mass[:, None] * ps.v ** 2))

    def one(s, _):
        a, _ = policy(s.obs, key)
        ns = jax.vmap(env.step)(s, a)
        ns = jax.tree_util.tree_map(
            lambda new, old: jnp.where(
                jnp.reshape(s.done, s.done.shape + (1,) * (new.ndim - 1)) > 0, old, new), ns, s)
        return ns, dict(jax.vmap(record)(ns.pipeline_state), done=ns.done,
                        success=ns.metrics["success"])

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
            peak_friction_ratio=float((sl["ft"][1:] / np.maximum(sl["fn"][1:], 1e-9)).max()),
            beyond_cone=float(sl["excess"][1:].sum() / max(sl["ft_abs"][1:].sum(), 1e-9)),
            peak_kinetic_mJ=float(sl["ke"].max() * 1e-3)))  # kg mm²/s² = µJ
    out = dict(run=str(run), checkpoint=str(ckpt), env_config=cfg, control_steps=k,
               weight_N=weight * 1e-3,
               success_rate=float(np.mean([e["success"] for e in episodes])))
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
    over = {k: _value(v) for k, v in (kv.split("=", 1) for kv in a.env_set)}
    res = []
    for run in a.runs:
        res.append(motion(run, a.goals, a.seed, env_overrides=over))
        r = res[-1]
        print(f"{run}: success {r['success_rate']:.0%}; median / max: " + ", ".join(
            f"{k} {r[f'median_{k}']:.3g} / {r[f'max_{k}']:.3g}" for k in KEYS), flush=True)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
