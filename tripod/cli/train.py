"""``python -m tripod.train`` (``tripod-train``): train a policy with PPO (Brax's algorithm
from Brax's parts; see :mod:`tripod.train.ppo`), or continue a stopped run exactly.

Examples::

    python -m tripod.train                   # preset residual: PPO on the scripted gait, ≈ 16 min
    python -m tripod.train --preset cpu      # the study's raw cable actions, 800k steps, ≈ 50 min
    python -m tripod.train --preset smoke    # TripodLeg in seconds
    python -m tripod.train --preset gpu      # long GPU run (raw cable actions)
    python -m tripod.train --env-set success_bonus=1000 --ppo-set learning_rate=1e-4
    python -m tripod.train --resume runs/train-TripodWalk-…  # continue a killed run exactly
    python -m tripod.train --extend runs/raw --steps 900000  # train a run further (new folder)
    python -m tripod.train --config runs/sweep-…/best_config.json   # a sweep's best config
"""

from __future__ import annotations

from tripod.cli.common import ArgumentParser, UsageError, add_common, guard, key_values, read_json
from tripod.train.config import PRESETS
from tripod.train.ppo import extend, train

PROG = "python -m tripod.train"


def _read_config(path, env_override):
    """(env, env overrides, PPO overrides, preset) from a config JSON."""
    rc = read_json(path, "--config")
    if not isinstance(rc, dict) or not isinstance(rc.get("ppo"), dict):
        raise UsageError(f"--config {path} needs a 'ppo' mapping (and 'env', 'env_config')")
    env = env_override or rc.get("env")
    env_cfg = dict(rc.get("env_config") or {}) if env == rc.get("env") else {}
    return env, env_cfg, dict(rc["ppo"]), rc.get("preset")


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("--preset", default=None, choices=list(PRESETS),
                   help="; ".join(f"{k}: {v[3]}" for k, v in PRESETS.items()))
    p.add_argument("--env", default=None, help="env name (default: the preset's)")
    p.add_argument("--env-set", nargs="*", help="env config overrides KEY=VALUE")
    p.add_argument("--ppo-set", nargs="*", help="PPO overrides KEY=VALUE")
    p.add_argument("--steps", type=int, default=None, help="num_timesteps override")
    add_common(p, out="runs", seed=None, out_help="parent of the run folder (default runs)")
    p.add_argument("--resume", default=None, metavar="RUN",
                   help="continue this run folder from its newest intact checkpoint, with its "
                        "own config (no other settings)")
    p.add_argument("--extend", default=None, metavar="RUN",
                   help="train this run (finished or not) further, from its newest intact "
                        "checkpoint, in a new folder (--out/--name, default runs/<RUN>-<steps>k): "
                        "whole epochs of its own size up to --steps env steps in all, with its "
                        "own config (no other settings)")
    p.add_argument("--name", default=None, help="run folder name")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--config", default=None,
                   help="JSON with env, env_config, ppo (a run's config.json or a sweep's "
                        "best_config.json); --env-set/--ppo-set still apply on top")
    return p


def _own_config(a, what: str, more=()) -> None:
    """Refuse the settings a run's own config makes (and ``more``) beside --resume/--extend."""
    extra = [f"--{k.replace('_', '-')}" for k in ("preset", "env", "env_set", "ppo_set",
                                                  "seed", "config", *more)
             if getattr(a, k) is not None]
    if extra:
        raise UsageError(f"{what} with its own config; drop {extra}")


def run(argv=None):
    """Train; returns the run folder."""
    a = parser().parse_args(argv)
    if a.resume:
        _own_config(a, "--resume continues a run", ("steps", "name", "extend"))
        out = train(resume=a.resume, progress=not a.no_progress, evaluate=not a.no_eval)
        print(f"run folder: {out}")
        return out
    if a.extend:
        _own_config(a, "--extend trains a run further")
        if a.steps is None:
            raise UsageError("--extend needs --steps: the env steps in all, counting the run's")
        out = extend(a.extend, a.steps, out=a.out, run_name=a.name,
                     progress=not a.no_progress, evaluate=not a.no_eval)
        print(f"run folder: {out}")
        return out
    env_name, env_set, ppo, preset = a.env, {}, {}, a.preset
    if a.config:
        env_name, env_set, ppo, cfg_preset = _read_config(a.config, a.env)
        preset = preset or cfg_preset
    env_set.update(key_values(a.env_set, "--env-set"))
    ppo.update(key_values(a.ppo_set, "--ppo-set"))
    if a.steps is not None:
        ppo["num_timesteps"] = a.steps
    if a.seed is not None:
        ppo["seed"] = a.seed
    out = train(preset or "residual", env_name, env_set, ppo, out=a.out,
                progress=not a.no_progress, run_name=a.name, evaluate=not a.no_eval)
    print(f"run folder: {out}")
    return out


main = guard(PROG)(run)
