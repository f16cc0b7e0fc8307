"""Checkpoints of a training run: saving parameters with orbax, finding a run's newest
checkpoint, and rebuilding its policy from the run's own config."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
from flax.training import orbax_utils
from orbax import checkpoint as ocp

from tripod.train.config import PPOConfig, network_factory


def save_params(path: Path, params) -> Path:
    """Save (normalizer, policy, value) parameters with orbax."""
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
    ckpt = latest_checkpoint(run_or_ckpt)
    run = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} not found: cannot rebuild the network of {ckpt}")
    rc = json.loads(cfg_path.read_text())
    try:
        with warnings.catch_warnings():  # one host, the topology it was saved on: no risk
            warnings.filterwarnings("ignore", message="Sharding info not provided")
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
