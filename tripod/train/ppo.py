"""Training with Brax's PPO: presets, the run folder, checkpoints, metrics, policy loading.

A run folder ``runs/train-<env>-<time>/`` holds ``config.json`` (the resolved config: env name
and overrides, PPO settings, preset, device), ``checkpoints/<step:012d>/`` (orbax, one per eval,
written by ``ppo.train``), ``metrics.csv`` / ``metrics.jsonl`` (every eval), TensorBoard events
under ``tb/``, ``learning_curve.png``, and after training ``final/`` (the last parameters,
orbax), ``eval.json`` and ``goals_map.png`` (:mod:`tripod.train.evaluate`).
"""

from __future__ import annotations

import csv
import json
import threading
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from brax.envs.base import Wrapper
from brax.training.agents.ppo import train as ppo
from tensorboardX import SummaryWriter
from tqdm.auto import tqdm

from tripod.envs.base import as_dict, wrap_for_training
from tripod.train.checkpoints import latest_checkpoint, save_params
from tripod.train.compat import patch_jax
from tripod.train.config import make_env, network_factory, resolve
from tripod.train.evaluate import evaluate_run


class _StepTicker(Wrapper):
    """Tells the host after every batched training step how many env steps it took, so the
    progress bar moves between evaluations (Brax's ``ppo.train`` reports only at them). One
    ``jax.debug.callback`` per step of all copies; the computation is unchanged."""

    def __init__(self, env, tick):
        super().__init__(env)
        self._tick = tick

    def step(self, state, action):
        state = self.env.step(state, action)
        n = int(state.done.shape[0])
        jax.debug.callback(lambda: self._tick(n))
        return state


def _ticking_wrap(tick):
    """``wrap_env_fn`` for ``ppo.train`` whose first call (the training env; the second wraps
    the evaluation env, brax 0.14.2) also ticks the bar."""
    calls = []

    def wrap(env, **kw):
        wrapped = wrap_for_training(env, **kw)
        calls.append(env)
        return _StepTicker(wrapped, tick) if len(calls) == 1 else wrapped

    return wrap


class _Logger:
    """Writes metrics CSV/JSONL and TensorBoard, draws the learning curve, drives the bar."""

    def __init__(self, run: Path, total: int, progress: bool):
        self.run = run
        self.rows = []
        self.t0 = time.perf_counter()
        self.bar = tqdm(total=total, desc="ppo", unit="step", unit_scale=True,
                        disable=not progress, smoothing=0.05)
        self.bar.set_postfix_str("compiling")
        self.tb = SummaryWriter(str(run / "tb"))
        # redraw every few seconds so the elapsed time moves while XLA compiles
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        if progress:
            self._beat.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(5.0):
            self.bar.refresh()

    def tick(self, n: int) -> None:
        """Env steps done between evaluations (from the training env's step)."""
        if self.bar.n + n <= self.bar.total:
            self.bar.update(n)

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
        self._stop.set()
        if self._beat.is_alive():
            self._beat.join()
        self.bar.close()
        if self.tb is not None:
            self.tb.close()


def train(preset: str = "residual", env: str | None = None, env_overrides: dict | None = None,
          ppo_overrides: dict | None = None, out: str | Path = "runs",
          resume: str | Path | None = None, progress: bool = True, run_name: str | None = None,
          evaluate: bool = True) -> Path:
    """Train with Brax PPO and write the run folder (see the module docstring); returns it."""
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
            environment=environment, wrap_env_fn=_ticking_wrap(log.tick),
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
        evaluate_run(run, progress=progress)
    return run
