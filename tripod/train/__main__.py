"""``python -m tripod.train``: train a policy with Brax PPO (see :mod:`tripod.train.ppo`).

Examples::

    python -m tripod.train                                   # preset cpu: TripodWalk, ≈ 50 min
    python -m tripod.train --preset smoke                    # TripodLeg in seconds
    python -m tripod.train --preset gpu                      # long GPU run
    python -m tripod.train --env-set success_bonus=1000 --ppo-set learning_rate=1e-4
    python -m tripod.train --resume runs/train-TripodWalk-…  # restore its latest parameters
"""

from __future__ import annotations

import argparse
import sys


def _pairs(items, flag):
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"{flag}: expected KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = v
    return out


def main(argv=None):
    from tripod.train.ppo import PRESETS, train

    p = argparse.ArgumentParser(prog="python -m tripod.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=list(PRESETS),
                   help="; ".join(f"{k}: {v[3]}" for k, v in PRESETS.items()))
    p.add_argument("--env", default=None, help="env name (default: the preset's)")
    p.add_argument("--env-set", nargs="*", help="env config overrides KEY=VALUE")
    p.add_argument("--ppo-set", nargs="*", help="PPO overrides KEY=VALUE")
    p.add_argument("--steps", type=int, default=None, help="num_timesteps override")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--resume", default=None, help="run folder or checkpoint to start from")
    p.add_argument("--out", default="runs")
    p.add_argument("--name", default=None, help="run folder name")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    ppo = _pairs(a.ppo_set, "--ppo-set")
    if a.steps is not None:
        ppo["num_timesteps"] = a.steps
    if a.seed is not None:
        ppo["seed"] = a.seed
    try:
        run = train(a.preset, a.env, _pairs(a.env_set, "--env-set"), ppo, out=a.out,
                    resume=a.resume, progress=not a.no_progress, run_name=a.name,
                    evaluate=not a.no_eval)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"run folder: {run}")
    return run


if __name__ == "__main__":
    main()
