"""Batched sweep vs the same configurations one after another (issue #6).

Runs ``experiments/sweeps/leg_lr_entropy.yaml`` (8 TripodLeg configurations, one group) as one
batched sweep, then the 8 configurations one at a time through the same code (K = 1, compiled
once and reused), then — what a user would otherwise do — 8 runs of Brax's ``ppo.train``
(``python -m tripod.train``'s trainer, which compiles per run). Writes
``experiments/sweeps/bench-<machine>.json``::

    python experiments/sweep_bench.py [--machine cpu-2core] [--skip-brax] [--memory-only]

It also records XLA's memory analysis of the compiled training epoch for K = 1, 8 and 32
configurations (argument + temporary bytes), the basis for how many configurations fit on a
device of a given memory (an estimate until measured on that device).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import jax

HERE = Path(__file__).resolve().parent


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--sweep", default=str(HERE / "sweeps" / "leg_lr_entropy.yaml"))
    p.add_argument("--machine", default=f"cpu-{os.cpu_count()}core")
    p.add_argument("--skip-brax", action="store_true")
    p.add_argument("--memory-only", action="store_true",
                   help="only (re)compute the memory analysis into an existing JSON")
    a = p.parse_args()
    dst = HERE / "sweeps" / f"bench-{a.machine}.json"
    if a.memory_only:
        out = json.loads(dst.read_text()) if dst.exists() else {}
        out["memory"] = memory(a.sweep)
        dst.write_text(json.dumps(out, indent=1) + "\n")
        print(json.dumps(out["memory"], indent=1))
        return
    from tripod.train import batched, sweep
    from tripod.train.ppo import train

    spec = sweep.load_spec(a.sweep)
    configs = sweep.expand(spec)
    out = {"sweep": a.sweep, "configs": len(configs), "machine": a.machine,
           "cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "device": str(jax.devices()[0]), "jax": jax.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run = sweep.run(spec, run_dir=Path(tmp) / "batched", progress=False)
        out["batched_s"] = round(time.perf_counter() - t0, 1)
        timing = json.loads((run / "timing.json").read_text())
        out["batched_traces"] = timing["processes"][0]["chunks"][0]["traces"]
        rows = json.loads((run / "results.json").read_text())
        out["batched_final_reward"] = [round(r["final/eval/episode_reward"], 3) for r in rows]
        steps = rows[0]["env_steps"]
        out["env_steps_per_config"] = steps

        t0 = time.perf_counter()
        seq = []
        for c in configs:
            curves, prog, _ = batched.train_one(spec.env, c.env_cfg, c.ppo_cfg)
            seq.append(round(float(curves["eval/episode_reward"][-1]), 3))
        out["sequential_same_code_s"] = round(time.perf_counter() - t0, 1)
        out["sequential_final_reward"] = seq
        out["sequential_traces"] = dict(prog.traces)

        if not a.skip_brax:
            t0 = time.perf_counter()
            for i, c in enumerate(configs):
                over = {k: v for k, v in c.values.items()}
                over["seed"] = c.seed
                over.update(spec.ppo)
                train(spec.preset, spec.env, spec.env_config, over, out=tmp,
                      run_name=f"brax-{i}", progress=False, evaluate=False)
            out["sequential_brax_ppo_train_s"] = round(time.perf_counter() - t0, 1)
    out["speedup_vs_same_code"] = round(out["sequential_same_code_s"] / out["batched_s"], 2)
    if "sequential_brax_ppo_train_s" in out:
        out["speedup_vs_brax_ppo_train"] = round(
            out["sequential_brax_ppo_train_s"] / out["batched_s"], 2)
    out["batched_env_steps_per_s"] = round(len(configs) * steps / out["batched_s"], 1)
    out["memory"] = memory(a.sweep)
    print(json.dumps(out, indent=1))
    dst.write_text(json.dumps(out, indent=1) + "\n")
    print(f"→ {dst}")


def memory(sweep_file: str) -> dict:
    """XLA memory analysis of the compiled epoch at K = 1, 8, 32 configurations."""
    import numpy as np

    from tripod.train import batched, sweep

    spec = sweep.load_spec(sweep_file)
    c = sweep.expand(spec)[0]
    prog = batched.program(spec.env, c.env_cfg, c.ppo_cfg)
    h = batched.hypers_of(spec.env, c.env_cfg, c.ppo_cfg)
    res = {}
    for k in (1, 8, 32):
        hp = {n: np.full(k, v, np.float32) for n, v in h.items()}
        keys = jax.vmap(jax.random.PRNGKey)(np.arange(k, dtype=np.uint32))
        ts = jax.eval_shape(prog._init, keys, hp)
        m = prog._epoch.lower(ts, hp).compile().memory_analysis()
        res[f"K={k}"] = {"argument_MB": round(m.argument_size_in_bytes / 2**20, 2),
                         "temp_MB": round(m.temp_size_in_bytes / 2**20, 2),
                         "output_MB": round(m.output_size_in_bytes / 2**20, 2)}
    per = (res["K=32"]["argument_MB"] + res["K=32"]["temp_MB"]
           - res["K=8"]["argument_MB"] - res["K=8"]["temp_MB"]) / 24
    res["per_config_MB"] = round(per, 2)
    res["configs_in_78_GiB_estimate"] = int(78 * 1024 / max(per, 1e-6))
    res["note"] = ("XLA CPU memory analysis of the compiled epoch (TripodLeg group of the "
                   "sweep file); an estimate for a GPU of that memory, not a GPU measurement")
    return res


if __name__ == "__main__":
    main()
