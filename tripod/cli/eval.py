"""``python -m tripod.eval [RUN_OR_CHECKPOINT]`` (``tripod-eval``): evaluate a policy on the
study's protocol (see :mod:`tripod.train.evaluate`).

The study's protocol on TripodWalk: ``--goals`` (50) random goals from a seed, every episode
from the settled start at the origin, deterministic policy; reported: success rate, mean steps,
mean closest planar distance; ``eval.json`` and ``goals_map.png``. Then the path (a quarter
circle, or ``--waypoints FILE``): ``path.png``. ``--video`` also writes ``walk.gif``: the robot
walking to the first goals (see :mod:`tripod.robot.video`).

Examples::

    python -m tripod.eval                                  # the shipped policy
    python -m tripod.eval policies/tripod_walk_raw         # the raw-action policy
    python -m tripod.eval runs/train-… --goals 50 --seed 1 --video
    python -m tripod.eval --controller gait                # the scripted steering baseline
    python -m tripod.eval policies/tripod_walk_raw --env-set randomize_E=0.2 \\
        randomize_nu=0.2 randomize_friction=0.2        # E, ν, μ drawn ±20 % per goal
"""

from __future__ import annotations

import time

from tripod.cli.common import ArgumentParser, add_common, guard, key_values
from tripod.train.evaluate import SHIPPED, evaluate_controller, evaluate_run, load_waypoints

PROG = "python -m tripod.eval"


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("run", nargs="?", default=str(SHIPPED), help="run folder or checkpoint")
    p.add_argument("--controller", choices=["gait"], default=None,
                   help="evaluate the scripted steering baseline instead of a policy")
    p.add_argument("--directions", type=float, nargs="+", default=None,
                   help="gait directions (deg) of --controller gait (default: 0, 30, .., 330)")
    add_common(p, out=None, seed=0, out_help="output folder (default: runs/eval-<time>)")
    p.add_argument("--goals", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--path-steps", type=int, default=2000)
    p.add_argument("--radius", type=float, default=100.0)
    p.add_argument("--spacing", type=float, default=20.0)
    p.add_argument("--waypoints", default=None, help="(K, 2) waypoint file (mm)")
    p.add_argument("--no-path", action="store_true")
    p.add_argument("--video", action="store_true",
                   help="also write walk.gif: the robot walking to the first goals")
    p.add_argument("--video-goals", type=int, default=3, help="goals shown in the video")
    p.add_argument("--env-set", nargs="*", help="env config overrides KEY=VALUE on top of the "
                   "run's (e.g. domain randomisation: randomize_E=0.2)")
    return p


def run(argv=None) -> dict:
    """Evaluate; returns the results written to ``eval.json``."""
    p = parser()
    a = p.parse_args(argv)
    for k in ("goals", "max_steps", "video_goals"):
        if getattr(a, k) < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1, got {getattr(a, k)}")
    for k in ("path_steps",):
        if getattr(a, k) < 0:
            p.error(f"--{k.replace('_', '-')} must be >= 0, got {getattr(a, k)}")
    out = a.out or f"runs/eval-{time.strftime('%Y%m%d-%H%M%S')}"
    wp = load_waypoints(a.waypoints) if a.waypoints else None
    video = a.video_goals if a.video else 0
    env_set = key_values(a.env_set, "--env-set")
    if a.controller:
        res = evaluate_controller(out, a.goals, a.seed, a.max_steps, a.path_steps, a.radius,
                                  a.spacing, wp, progress=not a.no_progress, path=not a.no_path,
                                  directions=a.directions, video_goals=video,
                                  env_overrides=env_set)
    else:
        res = evaluate_run(a.run, out, a.goals, a.seed, a.max_steps, a.path_steps, a.radius,
                           a.spacing, wp, progress=not a.no_progress, path=not a.no_path,
                           video_goals=video, env_overrides=env_set)
    if "goals" in res:
        g = res["goals"]
        print(f"success {100 * g['success_rate']:.0f} % of {g['n_goals']}, mean steps "
              f"{g['mean_steps']:.0f}, mean closest {g['mean_closest_distance_mm']:.1f} mm")
    if "path" in res:
        q = res["path"]
        print(f"path: mean deviation {q['mean_deviation_mm']:.1f} mm, max "
              f"{q['max_deviation_mm']:.1f} mm, {q['steps']} steps")
    if "mean_final_distance_mm" in res:
        print(f"leg: mean final distance {res['mean_final_distance_mm']:.2f} mm")
    print(f"→ {out}/eval.json")
    return res


main = guard(PROG)(run)
