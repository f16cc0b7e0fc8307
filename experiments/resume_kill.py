"""Kill a training run with SIGKILL at random moments, resume it, compare with the run never
stopped (issue #22: exact resume).

    python experiments/resume_kill.py --out experiments/reliability/resume-kill-cpu-2core.json

Each trial starts ``python -m tripod.train`` (a small TripodLeg run with several
evaluations, i.e. checkpoints) in a subprocess, kills it with ``kill -9`` after a random
delay (uniform between the first checkpoint and the end), resumes it with ``--resume RUN``
alone, and checks that the final parameters equal the uninterrupted run's bit for bit and
that metrics.jsonl holds each evaluation once.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
from orbax import checkpoint as ocp

ARGS = ["--preset", "smoke", "--ppo-set", "num_evals=6", "num_timesteps=40000",
        "--no-eval", "--no-progress"]


def _train(out: Path, name: str, extra=()):
    return subprocess.Popen([sys.executable, "-m", "tripod.train", *ARGS, "--out", str(out),
                             "--name", name, *extra], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _rows(run: Path) -> list[dict]:
    """metrics.jsonl without the wall clock (which a resumed run cannot repeat)."""
    return [{k: v for k, v in json.loads(x).items() if k != "wall_s"}
            for x in (run / "metrics.jsonl").read_text().splitlines()]


def _wait_first_checkpoint(run: Path) -> None:
    while not (run / "checkpoints").is_dir() or not any(
            d.name.isdigit() for d in (run / "checkpoints").iterdir()):
        time.sleep(0.2)


def _leaves(path: Path):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(
        ocp.PyTreeCheckpointer().restore(path.absolute()))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", default="runs/resume-kill")
    p.add_argument("--out", default="experiments/reliability/resume-kill-cpu-2core.json")
    a = p.parse_args()
    rnd = random.Random(a.seed)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ref_name = f"ref-{time.strftime('%H%M%S')}"
    ref = _train(work, ref_name)
    _wait_first_checkpoint(work / ref_name)
    t_first = time.perf_counter()
    ref.wait()
    wall_ref = time.perf_counter() - t0
    after_first = time.perf_counter() - t_first  # the window a kill can land in
    ref_leaves = _leaves(work / ref_name / "final")
    ref_rows = _rows(work / ref_name)
    trials = []
    for t in range(a.trials):
        name = f"trial{t}-{time.strftime('%H%M%S')}"
        proc = _train(work, name)
        run = work / name
        _wait_first_checkpoint(run)
        delay = rnd.uniform(0.0, 0.9 * after_first)
        time.sleep(delay)
        alive = proc.poll() is None
        if alive:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        ckpts = sorted(d.name for d in (run / "checkpoints").iterdir())
        if not alive:  # it finished first: nothing to resume
            trials.append({"killed_after_s": round(delay, 1), "killed": False})
            continue
        t1 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "tripod.train", "--resume", str(run),
                              "--no-eval", "--no-progress"], capture_output=True, text=True)
        same = res.returncode == 0 and all(
            np.array_equal(x, y) for x, y in zip(ref_leaves, _leaves(run / "final"),
                                                 strict=True))
        rows = _rows(run)
        trials.append({"killed_after_s": round(delay, 1), "killed": alive,
                       "checkpoint_folders_left": ckpts, "resume_rc": res.returncode,
                       "resume_wall_s": round(time.perf_counter() - t1, 1),
                       "final_parameters_bit_identical": bool(same),
                       "metrics_rows_equal_but_wall_clock": rows == ref_rows,
                       "resume_said": [x for x in res.stdout.splitlines() if "resumed" in x
                                       or "corrupt" in x or "over" in x]})
        print(trials[-1], flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(["python -m tripod.train", *ARGS]),
                               "uninterrupted_wall_s": round(wall_ref, 1),
                               "first_checkpoint_to_end_s": round(after_first, 1),
                               "trials": trials,
                               "date": time.strftime("%Y-%m-%d %H:%M")}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
