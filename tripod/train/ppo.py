"""Training runs: one PPO trainer for ``python -m tripod.train`` and sweeps, the run folder, its
metrics and checkpoints, and an exact resume.

:func:`train` runs the PPO of :mod:`tripod.train.batched` (Brax's networks, losses, acting and
running statistics with optax, step for step Brax's ``ppo.train``) for one configuration
(K = 1): the same code the sweeps run. Brax's own trainer stays reachable as
:func:`train_brax`, the reference the tests compare the curves with.

A run folder ``runs/train-<env>-<time>/`` holds ``config.json`` (the resolved config: env name
and overrides, PPO settings, preset, device), ``checkpoints/<step:012d>/`` (one per eval: the
policy for :func:`~tripod.train.checkpoints.load_policy` and the full trainer state),
``metrics.csv`` / ``metrics.jsonl`` (every eval), TensorBoard events under ``tb/``,
``learning_curve.png``, and after training ``final/`` (the last parameters, orbax),
``eval.json`` and ``goals_map.png`` (:mod:`tripod.train.evaluate`).

``train(resume=RUN)`` continues a run in its own folder from its newest intact checkpoint,
with its own config, to the same total steps, appending to its metrics and TensorBoard log: a
run killed at any moment loses at most the work since its last evaluation, and on a CPU it
ends with the same parameters, bit for bit, as the run never stopped (the same compiled
program continues from the same saved arrays). A state saved by an earlier version of tripod
resumes if it lacks only step outputs (:data:`STEP_OUTPUTS`: diagnostics added since); any
other difference is refused in one line.

``extend(RUN, steps)`` trains a run further, finished or not, in a new run folder: it starts
from the run's newest intact trainer state and adds whole epochs of the run's own size until
``steps`` env steps in all (one evaluation and checkpoint after each, as before). On a CPU its
parameters are, bit for bit, those of one run trained to that length from the start.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import threading
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from brax.envs.base import Wrapper
from brax.training.agents.ppo import train as ppo
from flax import serialization
from tensorboardX import SummaryWriter
from tqdm.auto import tqdm

from tripod import envs
from tripod.envs.base import as_dict, wrap_for_training
from tripod.train import batched
from tripod.train.checkpoints import (
    latest_checkpoint,
    load_trainer_state,
    save_checkpoint,
    save_params,
)
from tripod.train.compat import patch_jax
from tripod.train.config import PPOConfig, make_env, network_factory, resolve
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

    def __init__(self, run: Path, total: int, progress: bool, rows=(), start: int = 0):
        self.run = run
        self.rows = list(rows)  # a resumed run's rows up to its checkpoint
        self.t0 = time.perf_counter() - (self.rows[-1]["wall_s"] if self.rows else 0.0)
        self.bar = tqdm(total=total, initial=min(start, total), desc="ppo", unit="step",
                        unit_scale=True, disable=not progress, smoothing=0.05)
        self.bar.set_postfix_str("compiling")
        # purge_step: TensorBoard drops events a killed run logged after its checkpoint
        self.tb = SummaryWriter(str(run / "tb"), purge_step=start if self.rows else None)
        if self.rows:
            self._write_rows()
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
        self._write_rows()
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

    def _write_rows(self) -> None:
        """metrics.jsonl and metrics.csv with every row so far (rewritten whole, so a resumed
        run's files hold each evaluation once)."""
        with open(self.run / "metrics.jsonl", "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in self.rows)
        keys = sorted({k for r in self.rows for k in r})
        with open(self.run / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)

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


def train_brax(preset: str = "residual", env: str | None = None,
               env_overrides: dict | None = None, ppo_overrides: dict | None = None,
               out: str | Path = "runs", resume: str | Path | None = None,
               progress: bool = True, run_name: str | None = None,
               evaluate: bool = True) -> Path:
    """Train with Brax's own ``ppo.train`` (the reference trainer) and write a run folder;
    ``resume`` restores parameters only (a new run). :func:`train` is the project's trainer."""
    patch_jax()
    name, env_cfg, cfg = resolve(preset, env, env_overrides, ppo_overrides)
    restore = None
    if resume is not None:
        restore = latest_checkpoint(resume)
    run, resolved = _new_run(out, run_name, name, env_cfg, cfg, preset, trainer="brax",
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
            environment=environment,
            wrap_env_fn=_ticking_wrap(log.tick) if progress else wrap_for_training,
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


def train(preset: str = "residual", env: str | None = None, env_overrides: dict | None = None,
          ppo_overrides: dict | None = None, out: str | Path = "runs",
          resume: str | Path | None = None, progress: bool = True, run_name: str | None = None,
          evaluate: bool = True, _after_checkpoint=None) -> Path:
    """Train one configuration and write the run folder (see the module docstring).

    Args:
      preset, env, env_overrides, ppo_overrides: the configuration (see
        :func:`tripod.train.config.resolve`).
      out, run_name: the run folder is ``out/run_name`` (default ``train-<env>-<time>``).
      resume: a run folder to continue (its own config; give no other settings).
      evaluate: run the study's evaluation at the end.

    Returns the run folder.
    """
    patch_jax()
    if resume is not None:
        if env is not None or env_overrides or ppo_overrides or run_name is not None:
            raise ValueError("resume continues a run with its own config: give no env, "
                             "overrides or run name with it")
        run, resolved, name, env_cfg, cfg = _resumed(resume)
    else:
        name, env_cfg, cfg = resolve(preset, env, env_overrides, ppo_overrides)
        run, resolved = _new_run(out, run_name, name, env_cfg, cfg, preset, trainer="batched")
    prog = batched.program(name, env_cfg, cfg)
    resolved.update(observation_size=prog.env.observation_size,
                    action_size=prog.env.action_size)
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    start, rows, state = _restore(run, prog) if resume is not None else (0, [], None)
    print(f"tripod.train: preset {resolved['preset']!r}, env {name}, device "
          f"{resolved['device']}, {cfg.num_timesteps:,} env steps"
          + (f", resumed at {start:,}" if resume is not None else "") + f" → {run}", flush=True)
    log = _Logger(run, cfg.num_timesteps, progress, rows, start)
    hyper = batched.hypers_of(name, env_cfg, cfg)

    def on_eval(i, steps, metrics):
        log(int(steps[0]), {k: v[0] for k, v in metrics.items() if k != "env_steps"})

    def on_checkpoint(i, ts, curves):
        step = int(np.asarray(ts.env_steps)[0])
        save_checkpoint(run, step, prog.policy_params(ts, 0),
                        {"eval_index": i, "state": ts, "rows": len(log.rows),
                         "curves": {k: np.stack(v) for k, v in curves.items()}})
        if _after_checkpoint is not None:  # tests: stop here as a killed run would
            _after_checkpoint(i)

    prog.on_step = log.tick if progress else None  # no bar: the cacheable quiet program
    try:
        _, ts = prog.run([cfg.seed], {k: [v] for k, v in hyper.items()}, on_eval,
                         resume=state, on_checkpoint=on_checkpoint)
    finally:
        prog.on_step = None
        log.close()
    save_params(run / "final", prog.policy_params(ts, 0))
    # the metrics' clock: a resumed run's own time plus its parts' up to the checkpoint it
    # resumed from (a killed part never wrote train_seconds; its work after that is redone)
    resolved["train_seconds"] = round(time.perf_counter() - log.t0, 1)
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    if evaluate and name in ("TripodWalk", "TripodLeg"):
        evaluate_run(run, progress=progress)
    return run


def _new_run(out, run_name, name, env_cfg, cfg, preset, **extra):
    """A fresh, empty run folder and its resolved config (env, PPO settings, preset, device)."""
    run = _empty_folder(Path(out) / (run_name
                                      or f"train-{name}-{time.strftime('%Y%m%d-%H%M%S')}"))
    device = jax.devices()[0]
    return run, dict(env=name, env_config=as_dict(env_cfg), ppo=as_dict(cfg), preset=preset,
                     device=f"{device.platform}:{device.device_kind}", **extra)


def extend(source: str | Path, steps: int, out: str | Path | None = None,
           run_name: str | None = None, progress: bool = True, evaluate: bool = True) -> Path:
    """Train a run further, in a new run folder (the source is left as it is).

    The new run starts from the source's newest intact trainer state and trains whole epochs
    of the source's size (its ``num_timesteps / (num_evals − 1)``, rounded up to whole
    training steps) until at least ``steps`` env steps in all; its config is the source's with
    ``num_timesteps`` and ``num_evals`` grown to match and ``extended_from`` naming the
    checkpoint. The epoch program, the training key and the optimiser state carry on, so the
    parameters are those of one run trained that long from the start; only the evaluations'
    goals differ (their keys are split from the seed over the new number of evaluations). It
    is itself a run folder: ``train(resume=...)`` continues it if it is stopped.

    Args:
      source: a run folder trained by :func:`train` (finished or stopped).
      steps: env steps in all, counting the source's; more than it has trained.
      out, run_name: the new folder is ``out/run_name`` (default: beside the source, named
        ``<source>-<steps/1000>k``).
      progress, evaluate: as for :func:`train`.

    Returns the new run folder.
    """
    src, resolved, name, env_cfg, cfg = _read_run(source, "extend")
    epoch = batched.Program.epoch_steps(cfg) * batched.Program.training_step_size(cfg)
    ckpt, saved = load_trainer_state(src, report=lambda m: print(f"tripod.train: {m}"))
    if ckpt is None:
        raise ValueError(f"cannot extend {src}: it has no intact checkpoint")
    done = int(ckpt.name)
    epochs = math.ceil(int(steps) / epoch)
    if epochs * epoch <= done:
        raise ValueError(f"cannot extend {src} to {int(steps):,} env steps: it has trained "
                         f"{done:,} (epochs of {epoch:,}); give more")
    run = _empty_folder(Path(out if out is not None else src.parent)
                        / (run_name or f"{src.name}-{epochs * epoch // 1000}k"))
    resolved = dict(resolved, ppo=dict(resolved["ppo"], num_timesteps=epochs * epoch,
                                       num_evals=epochs + 1),
                    extended_from=str(ckpt.absolute()))
    resolved.pop("train_seconds", None)
    (run / "config.json").write_text(json.dumps(resolved, indent=1))
    shutil.copytree(ckpt, run / "checkpoints" / ckpt.name)
    if (src / "tb").is_dir():  # the whole curve in one TensorBoard log
        shutil.copytree(src / "tb", run / "tb")
    if (src / "metrics.jsonl").exists():
        rows = (src / "metrics.jsonl").read_text().splitlines()[:int(saved["rows"])]
        (run / "metrics.jsonl").write_text("".join(r + "\n" for r in rows))
    return train(resume=run, progress=progress, evaluate=evaluate)


def _empty_folder(run: Path) -> Path:
    """``run``, created; a folder that exists with something in it is refused (a run's
    results are never overwritten)."""
    if run.exists() and any(run.iterdir()):
        raise FileExistsError(f"run folder {run} exists and is not empty")
    run.mkdir(parents=True, exist_ok=True)
    return run


def _read_run(source, verb: str):
    """(run, resolved config, env name, env config, PPOConfig) of a run folder of
    :func:`train`, for ``verb`` ("resume", "extend") in its errors."""
    run = Path(source)
    path = run / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"cannot {verb} {run}: no config.json (not a run folder)")
    try:
        resolved = json.loads(path.read_text())
        name = resolved["env"]
        env_cfg = envs.make_config(name, resolved["env_config"])
        cfg = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in resolved["ppo"].items()})
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"cannot {verb} {run}: config.json is not a run's config ({err})"
                         ) from None
    if resolved.get("trainer") != "batched":
        raise ValueError(f"cannot {verb} {run}: it was trained by Brax's ppo.train, which "
                         f"keeps no trainer state; train it again")
    return run, resolved, name, env_cfg, cfg


def _resumed(resume):
    """(run, resolved config, env name, env config, PPOConfig) of a run folder to continue."""
    run, resolved, name, env_cfg, cfg = _read_run(resume, "resume")
    if (run / "final").exists():
        raise ValueError(f"{run} is finished (it has final/); nothing to resume (extend "
                         f"trains it further in a new folder)")
    return run, resolved, name, env_cfg, cfg


#: Fields of the env state that every step writes and nothing reads (the solver's diagnostics,
#: the env's metrics and their episode sums): a saved state without one of them (saved by an
#: earlier version) resumes with it at zero, exactly as a state that has it.
STEP_OUTPUTS = ("diag", "metrics", "episode_metrics")


def _fill_outputs(saved: dict, target: dict, path: str = "") -> list[str]:
    """Add, in place, the leaves of ``target`` (a state dict of shapes) that ``saved`` lacks
    under an ``env_state`` field named in :data:`STEP_OUTPUTS`, as zeros; returns their
    paths. Other differences are left for the restore to refuse."""
    filled = []
    for k, want in target.items():
        where = f"{path}/{k}"
        if k not in saved:
            leaves = jax.tree_util.tree_leaves(want)
            parts = where.split("/")
            if ("env_state" in parts and any(p in STEP_OUTPUTS for p in parts)
                    and all(hasattr(a, "shape") for a in leaves)):
                saved[k] = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), want)
                filled.append(where.removeprefix("/env_state/"))
        elif isinstance(want, dict) and isinstance(saved[k], dict):
            filled += _fill_outputs(saved[k], want, where)
    return filled


def _restore(run: Path, prog):
    """(start step, metric rows to keep, ``resume`` tuple for ``Program.run`` or None)."""
    ckpt, saved = load_trainer_state(run, report=lambda m: print(f"tripod.train: {m}"))
    if ckpt is None:
        print(f"tripod.train: {run} has no intact checkpoint; starting it over")
        return 0, [], None
    target = prog.state_shape(1)
    filled = _fill_outputs(saved["state"], serialization.to_state_dict(target))
    if filled:
        print(f"tripod.train: {ckpt.name} predates the step outputs {', '.join(filled)}; they "
              f"start at zero (every step writes them, nothing reads them)")
    try:
        ts = serialization.from_state_dict(target, saved["state"])
    except (ValueError, KeyError, TypeError) as err:  # flax names the missing field
        raise ValueError(f"cannot resume {run}: {ckpt.name} holds the trainer state of another "
                         f"version of tripod ({err}); train it again") from None
    shapes = [np.shape(a) for a in jax.tree_util.tree_leaves(ts)]
    want = [tuple(a.shape) for a in jax.tree_util.tree_leaves(target)]
    if shapes != want:
        raise ValueError(f"cannot resume {run}: {ckpt.name} holds a trainer state of other "
                         f"shapes than its config builds; train it again")
    ts = jax.tree_util.tree_map(jax.numpy.asarray, ts)
    curves = {k: list(np.asarray(v)) for k, v in saved["curves"].items()}
    rows = []
    if (run / "metrics.jsonl").exists():
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()
                if line.strip()][:int(saved["rows"])]
    return int(ckpt.name), rows, (int(saved["eval_index"]), ts, curves)
