"""Resident memory over a long training and a long rollout (issue #22: long runs stay flat).

    python experiments/memory_flat.py --out experiments/reliability/memory-cpu-2core.json

1. ``tripod.train.ppo.train`` on TripodLeg for ``--train-steps`` env steps (default 2M),
   with many evaluations (checkpoints, metrics, plots every one of them);
2. the robot on the floor stepped ``--rollout-steps`` (default 10,000) in compiled chunks of
   100 steps, ``--copies`` (8) copies, random commands, only the last state kept.

A sampler thread reads VmRSS from /proc/self/status every second; reported: RSS after
warm-up (the first 20 % of the samples dropped) at start and end, its largest value, and
the least-squares slope in MB per minute.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod import fem
from tripod.robot.scenes import study_floor, tripod_scene
from tripod.train import ppo


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class Sampler:
    def __init__(self):
        self.t0, self.samples = time.perf_counter(), []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop.wait(1.0):
            self.samples.append((time.perf_counter() - self.t0, _rss_mb()))

    def stop(self) -> dict:
        self._stop.set()
        self._th.join()
        s = np.asarray(self.samples)
        warm = s[int(0.2 * len(s)):]
        slope = np.polyfit(warm[:, 0] / 60.0, warm[:, 1], 1)[0] if len(warm) > 2 else np.nan
        return {"wall_s": round(float(s[-1, 0]), 1), "rss_mb_after_warmup_start":
                round(float(warm[0, 1]), 1), "rss_mb_end": round(float(warm[-1, 1]), 1),
                "rss_mb_max": round(float(s[:, 1].max()), 1),
                "slope_mb_per_min_after_warmup": round(float(slope), 3),
                "samples_every_10": s[::10].round(1).tolist()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--train-steps", type=int, default=2_000_000)
    p.add_argument("--rollout-steps", type=int, default=10_000)
    p.add_argument("--copies", type=int, default=8, help="robots in the rollout")
    p.add_argument("--out", default="experiments/reliability/memory-cpu-2core.json")
    a = p.parse_args()
    res = {}
    smp = Sampler()
    run = ppo.train("smoke", ppo_overrides={"num_timesteps": a.train_steps, "num_evals": 40},
                    out="runs", run_name=f"memory-{time.strftime('%H%M%S')}", progress=False,
                    evaluate=False)
    res["training"] = dict(smp.stop(), env="TripodLeg", env_steps=a.train_steps, run=str(run))
    print(res["training"] | {"samples_every_10": "..."}, flush=True)
    sc = tripod_scene(floor=study_floor(), dtype=jnp.float32)
    b = a.copies
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), sc.settled)
    chunk = jax.jit(lambda s, u: fem.rollout(sc.body, sc.params, s, u, batched=True,
                                             save_every=100)[0])
    rng = np.random.default_rng(0)
    smp = Sampler()
    for _ in range(a.rollout_steps // 100):
        u = jnp.asarray(rng.uniform(0, 25, (100, b, 9)), jnp.float32)
        state = chunk(state, u)
        state.x.block_until_ready()
    res["rollout"] = dict(smp.stop(), copies=b, steps=a.rollout_steps,
                          finite=bool(np.all(np.isfinite(np.asarray(state.x)))))
    print(res["rollout"] | {"samples_every_10": "..."}, flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
