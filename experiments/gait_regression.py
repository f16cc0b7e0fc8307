"""Do the searched gaits still walk as committed? A regression check after solver changes.

Runs 1,000 steps of the searched gait of each direction (one copy each, nominal parameters,
the robot scene) and compares the platform's travel with ``tripod/robot/gaits/check-robust.json``
(the nominal ``along_mm`` / ``side_mm`` recorded when the gaits were checked). It also reports
the most contacts active at once and any contact outside the contact-slot candidates. Walking
is chaotic at round-off level, so a few directions may differ by centimetres; most should agree
to a fraction of a millimetre when a change only reorders float32 arithmetic.

    python experiments/gait_regression.py --directions 0 30 90 150 180 270
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--directions", type=float, nargs="+", default=[0, 30, 90, 150, 180, 270])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--check", default=str(ROOT / "tripod/robot/gaits/check-robust.json"))
    a = p.parse_args(argv)

    from tripod import fem
    from tripod.robot.gait import gait_commands, tuned_gait
    from tripod.robot.scenes import tripod_scene

    sc = tripod_scene("tripod_coarse", dtype=jnp.float32)
    body = sc.body
    u = np.stack([gait_commands(body.cable_names, a.steps, tuned_gait(d))
                  for d in a.directions], 1)
    s0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(a.directions),) + x.shape),
                                sc.settled)
    run = jax.jit(lambda s, u: fem.rollout(body, sc.params, s, u, batched=True, remat=False,
                                           save_every=10))
    fin, traj = run(s0, jnp.asarray(u, jnp.float32))
    touching = np.linalg.norm(np.asarray(traj.contact), axis=-1) > 0  # (T, B, N)
    cand = np.zeros(body.n_nodes, bool)
    cand[np.asarray(body.slot_nodes)] = True
    travel = (np.asarray(sc.pose(fin.x).position) - np.asarray(sc.pose(sc.settled.x).position)
              )[:, :2]  # as experiments/gait_check.py measures it
    ref = {r["direction_deg"]: r for r in json.loads(Path(a.check).read_text())["results"]}
    print(f"most contacts at once {touching.sum(-1).max()} (slots {body.contact_slots}); "
          f"outside the slot candidates: {int((touching & ~cand).sum())}")
    print(f"{'dir':>5s} {'now mm':>8s} {'committed':>9s} {'diff':>7s}")
    for d, t in zip(a.directions, travel, strict=True):
        th = np.radians(d)
        along = t[0] * np.cos(th) + t[1] * np.sin(th)
        side = -t[0] * np.sin(th) + t[1] * np.cos(th)
        r = ref.get(d)
        if r is None:
            print(f"{d:5.0f} {np.hypot(along, side):8.1f}  (not in {Path(a.check).name})")
            continue
        diff = np.hypot(along - r["along_mm"], side - r["side_mm"])
        print(f"{d:5.0f} {np.hypot(along, side):8.1f} {np.hypot(r['along_mm'], r['side_mm']):9.1f}"
              f" {diff:7.1f}")


if __name__ == "__main__":
    main()
