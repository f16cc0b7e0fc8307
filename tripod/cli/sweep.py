"""``python -m tripod.sweep SWEEP_FILE`` (``tripod-sweep``): batched PPO hyperparameter sweeps
(see :mod:`tripod.train.sweep` for the file format and the outputs).

Examples::

    python -m tripod.sweep experiments/sweeps/leg_lr_entropy.yaml
    python -m tripod.sweep experiments/sweeps/leg_lr_entropy.yaml --dry-run   # list configs
    python -m tripod.sweep FILE --local-processes 2        # two jax.distributed processes here
    python -m tripod.sweep FILE --coordinator host0:1234 --num-processes 4 --process-id 2 \\
        --run-dir /shared/runs/sweep-x                     # one process of a multi-host sweep
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax

from tripod.cli.common import ArgumentParser, add_common, guard
from tripod.train import sweep

PROG = "python -m tripod.sweep"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("sweep_file", nargs="?")
    p.add_argument("--merge", default=None, metavar="RUN_DIR",
                   help="only merge the parts of a (multi-process) sweep run folder")
    add_common(p, out="runs", seed=False, out_help="parent folder of the run folder (default runs)")
    p.add_argument("--run-dir", default=None, help="exact run folder (shared by processes)")
    p.add_argument("--dry-run", action="store_true", help="list configurations and groups")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="finish a stopped sweep: train only its unfinished chunks")
    p.add_argument("--local-processes", type=int, default=None,
                   help="start N jax.distributed processes on this machine")
    p.add_argument("--coordinator", default=None, help="jax.distributed coordinator HOST:PORT")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--merge-timeout", type=float, default=7200.0,
                   help="seconds process 0 waits for the other processes' parts")
    return p


def run(argv=None):
    """Run (or merge, or list) a sweep; returns the run folder."""
    a = parser().parse_args(argv)
    try:
        if a.merge:
            run_dir = sweep.merge(a.merge)
            print(f"run folder: {run_dir}")
            return run_dir
        if a.resume:
            if a.sweep_file or a.run_dir:
                raise sweep.SweepError("--resume takes the run folder alone (its sweep.json "
                                       "holds the sweep)")
            run_dir = sweep.run(None, resume=a.resume, progress=not a.no_progress)
            print(f"run folder: {run_dir}")
            return run_dir
        if not a.sweep_file:
            raise sweep.SweepError("give a sweep file (or --merge RUN_DIR, --resume RUN_DIR)")
        spec = sweep.load_spec(a.sweep_file)
        configs = sweep.expand(spec)
        if a.dry_run:
            for gi, g in enumerate(sweep.groups(spec, configs)):
                print(f"group {gi}: {len(g)} configurations")
                for c in g:
                    print(f"  {c.id:>3} seed {c.seed}: {c.values}")
            return None
        if a.local_processes:
            return _launch_local(a, spec)
        process, count = 0, 1
        if a.coordinator:
            if a.num_processes is None or a.process_id is None:
                raise sweep.SweepError("--coordinator needs --num-processes and --process-id")
            jax.distributed.initialize(coordinator_address=a.coordinator,
                                       num_processes=a.num_processes, process_id=a.process_id)
            process, count = jax.process_index(), jax.process_count()
            if count > 1 and not a.run_dir:
                raise sweep.SweepError("a multi-process sweep needs the same --run-dir for all")
        run_dir = sweep.run(spec, out=a.out, run_dir=a.run_dir, progress=not a.no_progress,
                        process=process, count=count, merge_timeout_s=a.merge_timeout)
    except TimeoutError as err:  # parts of other processes missing: the run is incomplete
        raise ValueError(str(err)) from None
    if process == 0:
        print(f"run folder: {run_dir}")
    return run_dir


def _launch_local(a, spec) -> Path:
    """Start ``--local-processes`` copies of this command as one jax.distributed job."""
    n = a.local_processes
    if n < 1:
        raise ValueError("--local-processes must be >= 1")
    run_dir = Path(a.run_dir) if a.run_dir else Path(a.out) / (
        f"sweep-{spec.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    coord = f"127.0.0.1:{_free_port()}"
    base = [sys.executable, "-m", "tripod.sweep", a.sweep_file, "--run-dir", str(run_dir),
            "--coordinator", coord, "--num-processes", str(n),
            "--merge-timeout", str(a.merge_timeout)]
    if a.no_progress:
        base.append("--no-progress")
    procs = [subprocess.Popen(base + ["--process-id", str(i)], env=dict(os.environ))
             for i in range(n)]
    rcs = [pr.wait() for pr in procs]
    if any(rcs):
        raise ValueError(f"sweep processes exited with {rcs}")
    print(f"run folder: {run_dir}")
    return run_dir


main = guard(PROG)(run)
