"""Evaluation of a trained policy or the scripted controller (``python -m tripod.eval``,
:mod:`tripod.cli.eval`).

The study's protocol on TripodWalk: ``--goals`` (50) random goals from a seed, every episode
from the settled start at the origin, deterministic policy; reported: success rate, mean steps
(to success, or to the episode's end or fall), mean closest planar distance. Written:
``eval.json`` and ``goals_map.png`` (goals, each episode's closest position, green success /
red failure, a line joining each pair). Path following (TripodTrack): a quarter circle
(``--radius``, ``--spacing``) or ``--waypoints FILE`` ((K, 2) mm, .npy/.csv/.json); reported:
mean and max deviation from the path and steps taken; ``path.json`` + ``path.png``.
TripodLeg runs report the mean final tip distance over targets.

The default run is the policy shipped in ``policies/tripod_walk`` (:data:`SHIPPED`).
``--controller gait`` evaluates the scripted steering baseline (:class:`tripod.robot.gait.
GaitController`: the tuned gaits, re-aimed at the goal every gait cycle) the same way.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from tqdm.auto import tqdm

from tripod import envs
from tripod.paths import data_dir
from tripod.robot.gait import DIRECTIONS_12, GaitController, model_gait_dir
from tripod.robot.video import write_walk_gif
from tripod.train.checkpoints import latest_checkpoint, load_policy

#: The shipped default policy (package data; see :mod:`tripod.paths`).
SHIPPED = data_dir("policies") / "tripod_walk"


def _rollout_batch(env, policy, states, max_steps: int, chunk: int = 50, progress=True,
                   desc="eval", keep_x: bool = False):
    """Step a batch of env states with a deterministic policy until all are done or
    ``max_steps``; returns per-step (T, B) metrics, (T, B) done flags and (T, B, 3)
    platform/tip positions, and with ``keep_x`` also the (T, B, N, 3) node positions."""
    key = jax.random.PRNGKey(0)
    stateful = hasattr(policy, "init")  # a controller: init(batch), apply(state, obs)

    def one(carry, _):
        s, c = carry
        if stateful:
            a, c = policy.apply(c, s.obs)
        else:
            a, _ = policy(s.obs, key)
        ns = jax.vmap(env.step)(s, a)
        # done envs stay frozen (the protocol stops an episode at its end)
        ns = jax.tree_util.tree_map(
            lambda new, old: jnp.where(
                jnp.reshape(s.done, s.done.shape + (1,) * (new.ndim - 1)) > 0, old, new),
            ns, s)
        pos = _position(env, ns)
        return (ns, c), (ns.metrics, ns.done, pos) + ((ns.pipeline_state.x,) if keep_x else ())

    run = jax.jit(lambda s: jax.lax.scan(one, s, None, length=chunk))
    outs = []
    bar = tqdm(total=max_steps, desc=desc, disable=not progress, leave=False)
    s = states
    c = policy.init(states.obs.shape[0]) if stateful else ()
    for _ in range(-(-max_steps // chunk)):
        (s, c), o = run((s, c))
        outs.append(jax.tree_util.tree_map(np.asarray, o))
        bar.update(min(chunk, max_steps - bar.n))
        if bool(np.all(np.asarray(s.done) > 0)):
            break
    bar.close()
    metrics = {k: np.concatenate([o[0][k] for o in outs])[:max_steps] for k in outs[0][0]}
    done = np.concatenate([o[1] for o in outs])[:max_steps]
    pos = np.concatenate([o[2] for o in outs])[:max_steps]
    if keep_x:
        return metrics, done, pos, np.concatenate([o[3] for o in outs])[:max_steps]
    return metrics, done, pos


def _position(env, states):
    if hasattr(env, "pose"):
        return jax.vmap(lambda ps: env.pose(ps).position)(states.pipeline_state)
    return jax.vmap(lambda ps: env.scene.tip(ps.x) - env._tip0)(states.pipeline_state)


def control_steps(env) -> int:
    """Physics steps (0.01 s) per env step (action) of ``env``."""
    return int(getattr(env.config, "control_steps", 1))


def evaluate_goals(env, policy, n_goals: int = 50, seed: int = 0, max_steps: int = 1000,
                   progress: bool = True) -> dict:
    """The study's protocol on a TripodWalk env (see the module docstring). ``max_steps`` and
    the reported steps count physics steps of 0.01 s, as the study's, whatever the env's
    control period (an env holding each action for k steps gets ``max_steps / k`` actions)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n_goals)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    goals = np.asarray(s0.info["goal"])
    k = control_steps(env)
    t0 = time.perf_counter()
    m, done, pos = _rollout_batch(env, policy, s0, -(-max_steps // k), progress=progress,
                                  desc="goals")
    wall = time.perf_counter() - t0
    T = len(done)
    success = m["success"].max(0) > 0
    ended = done.max(0) > 0
    first = np.where(ended, np.argmax(done > 0, axis=0) + 1, T)
    dist = np.where(np.arange(T)[:, None] < first[None], m["distance"], np.inf)
    closest_t = np.argmin(dist, axis=0)
    closest = dist[closest_t, np.arange(n_goals)]
    closest_pos = pos[closest_t, np.arange(n_goals), :2]
    fell = m["fell"].max(0) > 0
    first = first * k  # physics steps
    return dict(n_goals=n_goals, seed=seed, max_steps=max_steps, control_steps=k,
                success_rate=float(success.mean()), mean_steps=float(first.mean()),
                mean_closest_distance_mm=float(closest.mean()),
                fell_rate=float(fell.mean()), wall_seconds=round(wall, 1),
                env_steps_per_second=round(float(first.sum()) / max(wall, 1e-9), 1),
                episodes=[dict(goal=goals[i].tolist(), success=bool(success[i]),
                               steps=int(first[i]), closest_mm=float(closest[i]),
                               closest_position=closest_pos[i].tolist(), fell=bool(fell[i]))
                          for i in range(n_goals)])


def plot_goals(path: Path, res: dict, origin=(0.0, 0.0)) -> None:
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for e in res["episodes"]:
        g, c = np.asarray(e["goal"]), np.asarray(e["closest_position"])
        col = "tab:green" if e["success"] else "tab:red"
        ax.plot([g[0], c[0]], [g[1], c[1]], "-", color=col, lw=0.8, alpha=0.7)
        ax.plot(*g, "x", color=col, ms=6)
        ax.plot(*c, "o", color=col, ms=4, mfc="none")
    ax.plot(*origin, "k*", ms=10, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{res['n_goals']} goals: success {100 * res['success_rate']:.0f} %, "
                 f"mean steps {res['mean_steps']:.0f}, closest "
                 f"{res['mean_closest_distance_mm']:.1f} mm", fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _path_deviation(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance (mm) of each point (T, 2) to a polyline (K, 2)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(np.einsum("tkd,kd->tk", points[:, None] - a[None], ab)
                / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - proj, axis=-1).min(1)


def evaluate_path(track_env, policy, max_steps: int = 2000, progress: bool = True) -> dict:
    """Follow the TripodTrack env's waypoints from the settled start; deviation from the path
    (start → waypoints polyline) over the steps taken (physics steps, as
    :func:`evaluate_goals`)."""
    s0 = jax.jit(jax.vmap(track_env.reset))(jax.random.split(jax.random.PRNGKey(0), 1))
    k = control_steps(track_env)
    m, done, pos = _rollout_batch(track_env, policy, s0, -(-max_steps // k), progress=progress,
                                  desc="path")
    T = len(done)
    end = int(np.argmax(done[:, 0] > 0) + 1) if done[:, 0].max() > 0 else T
    xy = pos[:end, 0, :2]
    wp = np.asarray(track_env.waypoints)
    poly = np.concatenate([np.asarray(track_env._xy0)[None], wp])
    dev = _path_deviation(xy, poly)
    reached = bool(m["success"][:end, 0].max() > 0)
    return dict(waypoints=wp.tolist(), steps=end * k, completed=reached,
                mean_deviation_mm=float(dev.mean()), max_deviation_mm=float(dev.max()),
                final_distance_to_end_mm=float(np.linalg.norm(xy[-1] - wp[-1])),
                path=xy[::5].tolist())


def record_video(path: Path, env, policy, n_goals: int, seed: int = 0, max_steps: int = 1000,
                 every: int = 10, progress: bool = True) -> Path:
    """``walk.gif``: the robot walking to the first ``n_goals`` goals of the protocol's seed,
    one episode after another (until success, a fall or ``max_steps``), a frame every
    ``every`` steps (see :func:`tripod.robot.video.write_walk_gif`)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), max(n_goals, 1))[:n_goals]
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    goals = np.asarray(s0.info["goal"])
    _, done, pos, x = _rollout_batch(env, policy, s0, max_steps, progress=progress,
                                     desc="video", keep_x=True)
    frames, times, which, trace = [], [], [], []
    dt = env.scene.body.config.dt * control_steps(env)  # s per env step
    for i in range(n_goals):
        end = int(np.argmax(done[:, i] > 0) + 1) if done[:, i].max() > 0 else len(done)
        ks = np.unique(np.append(np.arange(0, end, every), end - 1))
        frames.append(x[ks, i])
        times.append((ks + 1) * float(dt))
        which.append(np.full(len(ks), i))
        trace.append(pos[ks, i])
    return write_walk_gif(path, np.asarray(env.scene.body.tets), np.concatenate(frames),
                          np.concatenate(times), floor_level=_floor_level(env), goals=goals,
                          goal_index=np.concatenate(which), trace=np.concatenate(trace),
                          title=f"{n_goals} goals (seed {seed})")


def _floor_level(env):
    floor = env.scene.body.config.floor
    return None if floor is None else float(floor.level)


def plot_path(path: Path, res: dict, origin) -> None:
    fig, ax = plt.subplots(figsize=(5, 5))
    wp = np.concatenate([np.asarray(origin)[None], np.asarray(res["waypoints"])])
    ax.plot(wp[:, 0], wp[:, 1], "k--o", ms=3, label="path")
    xy = np.asarray(res["path"])
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", label="robot")
    ax.set_aspect("equal")
    ax.set_title(f"mean dev {res['mean_deviation_mm']:.1f} mm, max "
                 f"{res['max_deviation_mm']:.1f} mm, {res['steps']} steps", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate_leg(env, policy, n: int = 32, seed: int = 0, steps: int = 50,
                 progress: bool = True) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    m, _, _ = _rollout_batch(env, policy, s0, steps, chunk=steps, progress=progress,
                             desc="leg")
    return dict(n_targets=n, steps=steps, mean_final_distance_mm=float(m["distance"][-1].mean()),
                mean_reward=float(sum(m[k] for k in m if k.startswith("reward_")).mean()))


def load_waypoints(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"waypoint file not found: {path}")
    if path.suffix == ".npy":
        wp = np.load(path)
    elif path.suffix == ".json":
        wp = np.asarray(json.loads(path.read_text()), float)
    else:
        wp = np.loadtxt(path, delimiter=",", ndmin=2)
    if wp.ndim != 2 or wp.shape[1] != 2:
        raise ValueError(f"waypoints must be (K, 2), got {wp.shape} from {path}")
    return wp


#: env settings that only shape training: evaluation resets them to the env's defaults
PROTOCOL_KEYS = ("goal_quadrant_weights",)


def protocol_env_config(name: str, env_config: dict, overrides: dict | None = None) -> dict:
    """The env config a run is evaluated with: its own, with the training-only settings
    (``PROTOCOL_KEYS``: a goal curriculum's odds) back at the env's defaults, so that every
    policy meets the study's goals, then the caller's ``overrides``."""
    default = envs.default_config(name)
    protocol = {k: getattr(default, k) for k in PROTOCOL_KEYS if k in env_config}
    return {**env_config, **protocol, **(overrides or {})}


def evaluate_run(run_or_ckpt: str | Path = SHIPPED, out: str | Path | None = None,
                 n_goals: int = 50, seed: int = 0, max_steps: int = 1000,
                 path_steps: int = 2000, radius: float = 100.0, spacing: float = 20.0,
                 waypoints=None, progress: bool = True, path: bool = True,
                 video_goals: int = 0, env_overrides: dict | None = None) -> dict:
    """Evaluate a run (or checkpoint) and write ``eval.json`` (+ PNGs, and with
    ``video_goals`` > 0 ``walk.gif``) into ``out`` (default: the run folder).
    ``env_overrides`` change the run's env config (e.g. domain randomisation spreads; the
    observation and action must stay the policy's)."""
    ckpt = latest_checkpoint(run_or_ckpt)
    policy, rc = load_policy(ckpt)
    rc = dict(rc, env_config=protocol_env_config(rc["env"], rc["env_config"], env_overrides))
    run = Path(run_or_ckpt)
    out = Path(out) if out is not None else (run if run.is_dir() and (run / "config.json")
                                             .exists() else ckpt.parent)
    out.mkdir(parents=True, exist_ok=True)
    name = rc["env"]
    env_cfg = envs.make_config(name, rc["env_config"])
    env = envs.make(name, rc["env_config"])
    policy = jax.jit(policy)
    if env.observation_size != rc.get("observation_size", env.observation_size):
        raise ValueError(f"the env overrides change the observation size to "
                         f"{env.observation_size}; the policy takes {rc['observation_size']}")
    res = dict(env=name, checkpoint=str(ckpt), device=str(jax.devices()[0].device_kind),
               env_overrides=dict(env_overrides or {}))
    if name == "TripodLeg":
        res.update(evaluate_leg(env, policy, progress=progress))
    else:
        over = {k: v for k, v in rc["env_config"].items()
                if k in {f for f in env_cfg.__dataclass_fields__}}
        _walk_protocol(res, env, policy, over, out, n_goals, seed, max_steps,
                       path_steps if path else 0, radius, spacing, waypoints, progress,
                       video_goals)
    (out / "eval.json").write_text(json.dumps(res, indent=1))
    return res


def _walk_protocol(res: dict, env, policy, over: dict, out: Path, n_goals, seed, max_steps,
                   path_steps, radius, spacing, waypoints, progress, video_goals=0) -> None:
    """The 50-goal protocol on ``env`` and (``path_steps`` > 0) the path on a TripodTrack
    with the same config ``over``, for a policy or a controller; results into ``res``,
    maps into ``out``."""
    res["goals"] = evaluate_goals(env, policy, n_goals, seed, max_steps, progress)
    plot_goals(out / "goals_map.png", res["goals"], tuple(np.asarray(env._xy0)))
    if path_steps:
        # the same physics config (``over``): the walk env's scene and settled state serve
        track = envs.make("TripodTrack", {
            **over, "radius": radius, "spacing": spacing,
            "waypoints": () if waypoints is None else
            tuple(map(tuple, np.asarray(waypoints, float).tolist()))}, scene=env.scene)
        res["path"] = evaluate_path(track, policy, path_steps, progress)
        plot_path(out / "path.png", res["path"], tuple(np.asarray(env._xy0)))
    if video_goals:
        res["video"] = str(record_video(out / "walk.gif", env, policy, video_goals, seed,
                                        max_steps, progress=progress))


def evaluate_controller(out: str | Path, n_goals: int = 50, seed: int = 0,
                        max_steps: int = 1000, path_steps: int = 2000, radius: float = 100.0,
                        spacing: float = 20.0, waypoints=None, progress: bool = True,
                        path: bool = True, gait_dir=None, env_overrides: dict | None = None,
                        directions=None, video_goals: int = 0) -> dict:
    """The same protocol (``eval.json`` + PNGs in ``out``) for the scripted steering baseline
    :class:`tripod.robot.gait.GaitController` on TripodWalk's defaults (``env_overrides`` apply),
    with its gaits for ``directions`` (deg; default its 12), from ``gait_dir`` (default: those
    searched on the env's friction model, :func:`tripod.robot.gait.model_gait_dir`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    over = dict(env_overrides or {})
    cfg = envs.make_config("TripodWalk", over)
    if cfg.action_mode != "absolute" or cfg.control_steps != 1:
        raise ValueError("the gait controller needs action_mode='absolute' and control_steps=1")
    env = envs.make("TripodWalk", over)
    ctl = GaitController(env.scene.body.cable_names, directions or DIRECTIONS_12,
                         gait_dir=gait_dir or model_gait_dir(env.config.friction_model),
                         max_shortening=env.config.max_shortening)
    res = dict(env="TripodWalk", controller="gait", gaits=[dataclasses.asdict(g)
                                                           for g in ctl.gaits],
               directions_deg=list(ctl.directions),
               headings_deg=np.rad2deg(ctl.headings).round(1).tolist(),
               speeds_mm_per_1000_steps=np.round(ctl.speeds, 1).tolist(),
               device=str(jax.devices()[0].device_kind))
    _walk_protocol(res, env, ctl, over, out, n_goals, seed, max_steps,
                   path_steps if path else 0, radius, spacing, waypoints, progress, video_goals)
    (out / "eval.json").write_text(json.dumps(res, indent=1))
    return res
