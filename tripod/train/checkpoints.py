"""Checkpoints of a training run: saving parameters with orbax, finding a run's newest
checkpoint, rebuilding its policy from the run's own config, and the trainer's full state for
an exact resume.

A checkpoint ``checkpoints/<env_steps:012d>/`` holds the policy parameters (orbax: normalizer,
policy, value; what :func:`load_policy` reads) and ``trainer_state.msgpack``: everything the
trainer needs to continue as if never stopped (networks, optimizer state, normaliser, the
envs' states, RNG keys, env-step counter, evaluation index and the curves so far), with its
SHA-256 in ``trainer_state.sha256``. It is written into ``checkpoints/.tmp-<step>/`` and renamed
into place, so a process killed at any moment leaves either the whole checkpoint or none.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import jax
import numpy as np
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
from flax import serialization
from flax.training import orbax_utils
from orbax import checkpoint as ocp

from tripod.train.config import PPOConfig, network_factory


def save_params(path: Path, params) -> Path:
    """Save (normalizer, policy, value) parameters with orbax."""
    path = Path(path).absolute()
    ckpt = ocp.PyTreeCheckpointer()
    ckpt.save(path, params, force=True, save_args=orbax_utils.save_args_from_target(params))
    return path


STATE_FILE = "trainer_state.msgpack"
STATE_SUM = "trainer_state.sha256"


def save_checkpoint(run: Path, step: int, policy_params, state) -> Path:
    """Write ``checkpoints/<step>/`` atomically (see the module docstring); ``state`` is any
    pytree of arrays (numpy on the host)."""
    root = Path(run).absolute() / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{step:012d}"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_params(tmp, policy_params)
    data = serialization.msgpack_serialize(
        jax.tree_util.tree_map(np.asarray, serialization.to_state_dict(state)))
    with open(tmp / STATE_FILE, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    (tmp / STATE_SUM).write_text(hashlib.sha256(data).hexdigest())
    final = root / f"{step:012d}"
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def resumable_checkpoints(run: Path) -> list[Path]:
    """The run's checkpoints that carry a trainer state, newest first."""
    root = Path(run) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted((d for d in root.iterdir() if d.is_dir() and d.name.isdigit()
                   and (d / STATE_FILE).exists()), reverse=True)


def load_trainer_state(run: Path, report=print):
    """The newest intact trainer state of a run: ``(checkpoint folder, state dict)``, or
    ``(None, None)`` when there is none. A truncated or corrupt newest checkpoint (its SHA-256
    does not match, or it does not decode) is reported through ``report`` and the previous one
    used."""
    for ckpt in resumable_checkpoints(run):
        data = (ckpt / STATE_FILE).read_bytes()
        want = (ckpt / STATE_SUM).read_text().strip() if (ckpt / STATE_SUM).exists() else None
        if want != hashlib.sha256(data).hexdigest():
            report(f"checkpoint {ckpt.name} is truncated or corrupt (checksum mismatch); "
                   f"using the previous one")
            continue
        try:
            return ckpt, serialization.msgpack_restore(data)
        except Exception as err:  # msgpack raises several kinds for damaged bytes
            report(f"checkpoint {ckpt.name} does not decode ({err}); using the previous one")
    return None, None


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
