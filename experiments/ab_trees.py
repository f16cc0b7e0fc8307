"""In-process A/B of the robot's step between two trees: this checkout's ``tripod`` against
the package of an older commit, timed alternately in one process.

Two bench processes on the 2-core VM differ by ±20 % for the same program, and the VM's speed
drifts by 1.5× within an hour, so a change is measured here against the tree it changes: the
old commit's ``tripod/`` is extracted with ``git archive`` into a temporary folder as a package
named ``tripod_old`` (its imports rewritten; ``meshes/`` and ``policies/`` linked beside it),
both step programs are compiled, and ``--rounds`` rounds run each once (``--steps`` steps of
one ``lax.scan`` from the scene's start, new uniform 0..25 mm commands every step reached at
most at 500 mm/s: the bench's settings, element tangent, 4 CG iterations). Prints the largest
difference of the final node positions (a change of schedule moves float32 results at
round-off, amplified by the random commands), the median µs per copy-step, the per-round
ratio new ÷ old and each tree's floor ÷ free, and writes them as JSON::

    python experiments/ab_trees.py --old ba18c6e --copies 1024 --variants free smooth
    python experiments/ab_trees.py --old HEAD~2 --copies 4096 --rounds 4 --steps 4

A variant is one of ``experiments/ab_floor_cost.py``'s: ``free`` or a friction model
(``smooth``, ``projected``, ``lagged``) with the scene's slots, or e.g. ``smooth/0.125`` (the
roaming slots for an eighth of the copies), each compiled by ``ab_floor_cost.compiled_step``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from ab_floor_cost import ab_parser, compiled_step, parse_ab_args, time_rounds, write_result

ROOT = Path(__file__).resolve().parents[1]


def extract_old(rev: str, dest: Path) -> str:
    """``rev``'s ``tripod/`` as the package ``tripod_old`` under ``dest``; returns its commit."""
    sha = subprocess.run(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT,
                         capture_output=True, text=True)
    if sha.returncode:
        raise ValueError(f"--old {rev!r} is not a commit of {ROOT}")
    arch = dest / "old.tar"
    subprocess.run(["git", "archive", "-o", str(arch), sha.stdout.strip(), "tripod"], cwd=ROOT,
                   check=True)
    with tarfile.open(arch) as t:
        t.extractall(dest, filter="data")
    (dest / "tripod").rename(dest / "tripod_old")
    for kind in ("meshes", "policies"):
        (dest / kind).symlink_to(ROOT / kind)
    for f in (dest / "tripod_old").rglob("*.py"):
        s = f.read_text()
        s = re.sub(r"\btripod\.", "tripod_old.", s)
        s = re.sub(r"\bfrom tripod import\b", "from tripod_old import", s)
        s = re.sub(r"^import tripod$", "import tripod_old", s, flags=re.M)
        # its own FFI target names: two builds of a changed kernel source cannot share one
        s = re.sub(r'"tripod_(corot|chol|point|slot)_', r'"tripod_old_\1_', s)
        f.write_text(s)
    return sha.stdout.strip()


def main(argv=None) -> dict:
    p = ab_parser(__doc__, ["free", "smooth"])
    p.add_argument("--old", default="HEAD", help="the commit to compare against")
    a = parse_ab_args(p, argv)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            sha = extract_old(a.old, Path(tmp))
        except ValueError as e:
            p.error(str(e))
        sys.path.insert(0, tmp)
        fns = {(v, pkg): compiled_step(v, a.copies, a.steps, pkg=pkg)[:3]
               for v in a.variants for pkg in ("tripod_old", "tripod")}
    res = dict(old=sha, copies=a.copies, steps=a.steps, rounds=a.rounds,
               device=str(jax.devices()[0].device_kind), variants={})
    for v in a.variants:
        (fo, so, co), (fn, sn, cn) = fns[v, "tripod_old"], fns[v, "tripod"]
        dx = float(jnp.max(jnp.abs(fo(so, co).x - fn(sn, cn).x)))
        res["variants"][v] = dict(max_position_difference_mm=dx)
        print(f"{v}: largest final position difference, new against old: {dx:.2e} mm",
              flush=True)
    times = time_rounds(fns, a.rounds, a.steps, a.copies)
    for v in a.variants:
        old, new = np.asarray(times[v, "tripod_old"]), np.asarray(times[v, "tripod"])
        r = new / old
        out = res["variants"][v]
        out.update(old_us=np.round(old, 1).tolist(), new_us=np.round(new, 1).tolist(),
                   old_median=round(float(np.median(old)), 1),
                   new_median=round(float(np.median(new)), 1),
                   new_over_old_median=round(float(np.median(r)), 3))
        line = (f"{a.copies} copies  {v:<10} old {np.median(old):7.1f}  new {np.median(new):7.1f}"
                f" µs per copy-step (medians)  new ÷ old per round: median {np.median(r):.3f}")
        if v != "free" and "free" in a.variants:
            for tag, mine, free in (("old", old, times["free", "tripod_old"]),
                                    ("new", new, times["free", "tripod"])):
                q = mine / np.asarray(free)
                out[f"{tag}_over_free_median"] = round(float(np.median(q)), 3)
                line += f"  {tag} ÷ free {np.median(q):.3f}"
        print(line, flush=True)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
