"""Training with Brax's PPO: presets, the run folder, checkpoints, metrics, policy loading.

A run folder ``runs/train-<env>-<time>/`` holds ``config.json`` (the resolved config: env name
and overrides, PPO settings, preset, device), ``checkpoints/<step:012d>/`` (orbax, one per eval,
written by ``ppo.train``), ``metrics.csv`` / ``metrics.jsonl`` (every eval), TensorBoard events
under ``tb/``, ``learning_curve.png``, and after training ``final/`` (the last parameters,
orbax), ``eval.json`` and ``goals_map.png`` (:mod:`tripod.eval`).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Brax PPO settings (names as ``brax.training.agents.ppo.train.train``)."""

    num_timesteps: int = 800_000
    num_envs: int = 128
    episode_length: int = 1000
    unroll_length: int = 16
    batch_size: int = 128
    num_minibatches: int = 4
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-3
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    reward_scaling: float = 0.1
    max_grad_norm: float = 1.0
    normalize_observations: bool = True
    num_evals: int = 3
    num_eval_envs: int = 16
    deterministic_eval: bool = True
    policy_hidden: tuple = (64, 64)
    value_hidden: tuple = (128, 128)
    seed: int = 0

    def __post_init__(self):
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(f"batch_size × num_minibatches ({self.batch_size} × "
                             f"{self.num_minibatches}) must be a multiple of num_envs "
                             f"({self.num_envs})")
        for k in ("num_timesteps", "num_envs", "episode_length", "unroll_length", "batch_size",
                  "num_minibatches", "num_updates_per_batch", "num_evals", "num_eval_envs"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"PPOConfig.{k} must be >= 1, got {getattr(self, k)}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")


#: name → (env name, env overrides, PPO overrides, what it is for)
PRESETS = {
    "cpu": ("TripodWalk", {}, {},
            "the study's raw cable actions on a 2-core CPU, 800k env steps (≈ 50 min at ~300 "
            "env-steps/s)"),
    "gpu": ("TripodWalk", {}, dict(num_timesteps=50_000_000, num_envs=2048, batch_size=1024,
                                   num_minibatches=16, unroll_length=32, num_evals=20,
                                   num_eval_envs=128), "long GPU run: 50M env steps"),
    "residual": ("TripodWalk", {"action_mode": "residual"}, dict(num_timesteps=400_000),
                 "default: residual policy on the scripted steering gait, 400k env steps "
                 "(≈ 10 min on a 2-core CPU)"),
    "smoke": ("TripodLeg", {}, dict(num_timesteps=20_000, num_envs=32, episode_length=50,
                                    unroll_length=10, batch_size=32, num_minibatches=4,
                                    num_evals=2, num_eval_envs=16, learning_rate=1e-3),
              "seconds: TripodLeg smoke run (tests)"),
}


def resolve(preset: str, env: str | None = None, env_overrides: dict | None = None,
            ppo_overrides: dict | None = None):
    """(env name, env config, PPOConfig) of a preset with overrides (clear errors)."""
    from tripod import envs
    from tripod.envs.base import apply_overrides

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
    p_env, p_envo, p_ppo, _ = PRESETS[preset]
    name = env or p_env
    env_cfg = envs.make_config(name, {**(p_envo if name == p_env else {}),
                                      **(env_overrides or {})})
    ppo_cfg = apply_overrides(apply_overrides(PPOConfig(), p_ppo), ppo_overrides)
    return name, env_cfg, ppo_cfg


def network_factory(ppo_cfg: PPOConfig):
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(ppo_cfg.policy_hidden),
                             value_hidden_layer_sizes=tuple(ppo_cfg.value_hidden))


def make_env(name: str, env_cfg):
    from tripod import envs

    cls, _ = envs._lookup(name)
    return cls(env_cfg)


class _Logger:
    """Writes metrics CSV/JSONL and TensorBoard, draws the learning curve, drives the bar."""

    def __init__(self, run: Path, total: int, progress: bool):
        from tqdm.auto import tqdm

        self.run = run
        self.rows = []
        self.t0 = time.perf_counter()
        self.bar = tqdm(total=total, desc="ppo", unit="step", disable=not progress)
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"))
        except ImportError:  # pragma: no cover - tensorboardX is a dependency
            self.tb = None

    def __call__(self, step: int, metrics) -> None:
        row = {"step": int(step), "wall_s": round(time.perf_counter() - self.t0, 2)}
        row.update({k: float(np.asarray(v)) for k, v in metrics.items()
                    if np.ndim(v) == 0})
        self.rows.append(row)
        with open(self.run / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        keys = sorted({k for r in self.rows for k in r})
        with open(self.run / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(k, v, int(step))
            self.tb.flush()
        self.bar.n = min(int(step), self.bar.total)
        self.bar.set_postfix(reward=f"{row.get('eval/episode_reward', float('nan')):.1f}",
                             success=f"{row.get('eval/episode_success', float('nan')):.2f}")
        self.bar.refresh()
        self.plot()

    def plot(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps = [r["step"] for r in self.rows]
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        axes[0].plot(steps, [r.get("eval/episode_reward", np.nan) for r in self.rows], "o-")
        axes[0].set_xlabel("env steps")
        axes[0].set_ylabel("eval episode reward")
        for k, lab in (("eval/episode_success", "success"), ("eval/episode_fell", "fell")):
            axes[1].plot(steps, [r.get(k, np.nan) for r in self.rows], "o-", label=lab)
        axes[1].set_xlabel("env steps")
        axes[1].set_ylabel("per episode")
        axes[1].legend()
        fig.tight_layout()
        fig.savefig(self.run / "learning_curve.png", dpi=100)
        plt.close(fig)

    def close(self):
        self.bar.close()
        if self.tb is not None:
            self.tb.close()


def train(preset: str = "residual", env: str | None = None, env_overrides: dict | None = None,
          ppo_overrides: dict | None = None, out: str | Path = "runs",
          resume: str | Path | None = None, progress: bool = True, run_name: str | None = None,
          evaluate: bool = True) -> Path:
    """Train with Brax PPO and write the run folder (see the module docstring); returns it."""
    from brax.training.agents.ppo import train as ppo

    from tripod.envs.base import as_dict, wrap_for_training
    from tripod.train.compat import patch_jax

    patch_jax()
    name, env_cfg, cfg = resolve(preset, env, env_overrides, ppo_overrides)
    restore = None
    if resume is not None:
        restore = latest_checkpoint(resume)
    run = Path(out) / (run_name or f"train-{name}-{time.strftime('%Y%m%d-%H%M%S')}")
    if run.exists() and any(run.iterdir()):
        raise FileExistsError(f"run folder {run} exists and is not empty")
    run.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0]
    resolved = dict(env=name, env_config=as_dict(env_cfg), ppo=as_dict(cfg), preset=preset,
                    device=f"{device.platform}:{device.device_kind}",
                    resumed_from=None if restore is None else str(restore))
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    print(f"tripod.train: preset {preset!r}, env {name}, device {resolved['device']}, "
          f"{cfg.num_timesteps:,} env steps → {run}", flush=True)
    environment = make_env(name, env_cfg)
    resolved.update(observation_size=environment.observation_size,
                    action_size=environment.action_size)
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    log = _Logger(run, cfg.num_timesteps, progress)
    kw = {k: getattr(cfg, k) for k in (
        "num_timesteps", "num_envs", "episode_length", "unroll_length", "batch_size",
        "num_minibatches", "num_updates_per_batch", "learning_rate", "entropy_cost",
        "discounting", "gae_lambda", "clipping_epsilon", "reward_scaling", "max_grad_norm",
        "normalize_observations", "num_evals", "num_eval_envs", "deterministic_eval", "seed")}
    t0 = time.perf_counter()
    try:
        make_policy, params, _ = ppo.train(
            environment=environment, wrap_env_fn=wrap_for_training,
            network_factory=network_factory(cfg), progress_fn=log,
            save_checkpoint_path=str((run / "checkpoints").absolute()),
            restore_checkpoint_path=None if restore is None else str(restore), **kw)
    finally:
        log.close()
    wall = time.perf_counter() - t0
    save_params(run / "final", params)
    resolved["train_seconds"] = round(wall, 1)
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    if evaluate and name in ("TripodWalk", "TripodLeg"):
        from tripod.eval import evaluate_run

        evaluate_run(run, progress=progress)
    return run


# ------------------------------------------------------------------------- checkpoints


def save_params(path: Path, params) -> Path:
    """Save (normalizer, policy, value) parameters with orbax."""
    from flax.training import orbax_utils
    from orbax import checkpoint as ocp

    path = Path(path).absolute()
    ckpt = ocp.PyTreeCheckpointer()
    ckpt.save(path, params, force=True, save_args=orbax_utils.save_args_from_target(params))
    return path


def latest_checkpoint(run_or_ckpt: str | Path) -> Path:
    """The checkpoint folder of a run (``final/`` if present, else the newest
    ``checkpoints/<step>/``), or the given checkpoint folder itself."""
    p = Path(run_or_ckpt)
    if not p.exists():
        raise FileNotFoundError(f"no run or checkpoint at {p}")
    if (p / "final").is_dir():
        return (p / "final").absolute()
    if (p / "checkpoints").is_dir():
        steps = sorted(d for d in (p / "checkpoints").iterdir() if d.is_dir()
                       and d.name.isdigit())
        if not steps:
            raise FileNotFoundError(f"{p} has no checkpoints")
        return steps[-1].absolute()
    return p.absolute()


def load_policy(run_or_ckpt: str | Path, deterministic: bool = True):
    """Rebuild the policy of a run (brax 0.14.2's ``load_policy`` is broken: #607).

    Returns ``(policy_fn(obs, key) → (action, extras), run_config dict)``. Reads the run's
    ``config.json`` for the env and network sizes; raises FileNotFoundError or ValueError
    naming a missing or corrupt checkpoint.
    """
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks
    from orbax import checkpoint as ocp

    ckpt = latest_checkpoint(run_or_ckpt)
    run = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} not found: cannot rebuild the network of {ckpt}")
    rc = json.loads(cfg_path.read_text())
    try:
        restored = ocp.PyTreeCheckpointer().restore(ckpt)
    except Exception as err:  # orbax raises many kinds for bad folders
        raise ValueError(f"corrupt or unreadable checkpoint {ckpt}: {err}") from None
    if isinstance(restored, dict):
        restored = [restored[k] for k in sorted(restored, key=int)]
    if not isinstance(restored, (list, tuple)) or len(restored) < 2:
        raise ValueError(f"checkpoint {ckpt} does not hold (normalizer, policy, value)")
    norm, policy = restored[0], restored[1]
    if isinstance(norm, dict):
        norm = running_statistics.RunningStatisticsState(
            count=np.asarray(norm["count"]), mean=np.asarray(norm["mean"]),
            summed_variance=np.asarray(norm["summed_variance"]), std=np.asarray(norm["std"]))
    ppo_cfg = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in rc["ppo"].items()})
    obs_size, act_size = int(rc["observation_size"]), int(rc["action_size"])
    if np.asarray(norm.mean).shape[-1] != obs_size:
        raise ValueError(f"checkpoint {ckpt}: normalizer size {np.asarray(norm.mean).shape} "
                         f"does not match the run's observation size {obs_size}")
    nets = network_factory(ppo_cfg)(
        obs_size, act_size,
        preprocess_observations_fn=running_statistics.normalize
        if ppo_cfg.normalize_observations else (lambda x, y: x))
    make = ppo_networks.make_inference_fn(nets)
    return make((norm, policy), deterministic=deterministic), rc
