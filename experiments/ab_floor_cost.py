"""In-process A/B of the robot's step: the free robot against the robot on the floor, timed
alternately in one process (issue #18's floor ÷ free ratio).

Two bench processes on this VM differ by ±20 % for the same program; timed alternately in one
process the variants share the machine's state, so their ratio is steadier. Every variant is
compiled first, then ``--rounds`` rounds run each once: ``--steps`` steps (one ``lax.scan``)
from the scene's start (the free robot from rest, the floor scene from its settled state),
new uniform 0..25 mm commands every step, reached at most at 500 mm/s (the bench's
settings: element tangent, 4 CG iterations). Prints and writes the median µs per copy-step
of each variant and its ratio to the free robot's median::

    python experiments/ab_floor_cost.py --copies 1024 --variants free smooth:8 smooth:4 smooth:0
    python experiments/ab_floor_cost.py --copies 256 --variants free smooth:8 projected

A variant is ``free`` or ``<friction model>[:<roaming slots>][/<roaming share>]`` (the
scene's slots and share when omitted; ``smooth/1`` builds the roaming slots for every copy,
``smooth/0.125`` for an eighth of them, see ``make_body(contact_roaming_share=...)``),
optionally ``@<CG iterations>`` (default 4) and ``+<tangent>`` (``SimConfig.tangent``, default
``element``: ``free+warped``, ``smooth@2+warped``), and last ``%<bits>``, XLA CPU's preferred
vector width for that program alone (``compiler_options``, ``xla_cpu_prefer_vector_width``:
``free%512``); ``<friction model>:none`` turns the
preconditioner's contact slots off altogether (the shared P0 alone, from the same settled
state). The last step's relative residual (largest and median over the copies) is printed
beside the time: a cheaper variant that leaves the solve unconverged is not a faster one::

    python experiments/ab_floor_cost.py --copies 256 --variants free smooth smooth:none \
        smooth:none@8 smooth:none@16
"""

from __future__ import annotations

import argparse
import importlib
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem.types import TANGENTS


def _vector_width(variant: str):
    """``free%512`` → ("free", 512); ``free`` → ("free", None)."""
    variant, pct, bits = variant.partition("%")
    if pct and bits not in ("128", "256", "512"):
        raise ValueError(f"variant {variant + pct + bits!r}: the vector width must be 128, 256 "
                         "or 512")
    return variant, int(bits) if pct else None


def _parse(variant: str):
    """``free`` → (None, None, 4, None, "element"); ``smooth:8/1@6`` → ("smooth", 8, 6, 1.0,
    "element"); ``smooth:none`` → ("smooth", "none", 4, None, "element"); ``free+warped`` →
    (None, None, 4, None, "warped"). A ``%<bits>`` suffix is checked and left out."""
    variant = _vector_width(variant)[0]
    variant, plus, tangent = variant.partition("+")
    if plus and tangent not in TANGENTS:
        raise ValueError(f"variant {variant + plus + tangent!r}: the tangent must be one of "
                         f"{list(TANGENTS)}")
    tangent = tangent or "element"
    return (*_parse_solver(variant), tangent)


def _parse_solver(variant: str):
    """The variant less its tangent → (model, slots, CG iterations, roaming share)."""
    name, _, cg = variant.partition("@")
    if cg and not (cg.isdigit() and int(cg) >= 1):
        raise ValueError(f"variant {variant!r}: the CG iterations must be a count >= 1")
    cg = int(cg) if cg else 4
    name, slash, share = name.partition("/")
    if name == "free":
        if slash:
            raise ValueError(f"variant {variant!r}: the free robot has no roaming share")
        return None, None, cg, None
    if slash:
        try:
            share = float(share)
        except ValueError:
            share = None
        if share is None or not 0.0 < share <= 1.0:
            raise ValueError(f"variant {variant!r}: the roaming share must be a number in "
                             "(0, 1]")
    else:
        share = None
    model, _, slots = name.partition(":")
    if model not in ("projected", "lagged", "smooth"):
        raise ValueError(f"unknown variant {variant!r}: free or <friction model>[:<slots>]"
                         "[/<roaming share>][@<CG iterations>]")
    if slots and slots != "none" and not slots.isdigit():
        raise ValueError(f"variant {variant!r}: the roaming slots must be a count >= 0 or none")
    return model, (slots if slots == "none" else int(slots)) if slots else None, cg, share


def compiled_step(variant: str, copies: int, steps: int, seed: int = 0, pkg: str = "tripod",
                  **config):
    """The jitted ``steps``-step scan of ``variant`` for ``copies`` copies, compiled, with
    its inputs and the last step's residuals: ``(fn, state, controls, (largest, median))``.
    ``pkg`` names the package whose step it is (``experiments/ab_trees.py`` passes an old
    tree's, ``tripod_old``); ``config`` sets further ``SimConfig`` fields
    (``experiments/fused_step.py``: ``element_kernel="fused"``)."""
    fem = importlib.import_module(pkg + ".fem")
    _scene = importlib.import_module(pkg + ".cli.bench")._scene
    model, slots, cg, share, tangent = _parse(variant)
    cfg = fem.SimConfig(tangent=tangent, cg_iters=cg, max_cable_speed=500.0, **config)
    if model is None:
        body, params, s0 = _scene("tripod_coarse", cfg)
    else:
        body, params, s0 = _scene("tripod_coarse", cfg, True, 2 if model == "projected" else 1,
                                  "scene", model, None if slots == "none" else slots)
        if slots == "none":  # the step builds no slot correction without slots
            body = body.replace(contact_slots=0, contact_roaming_slots=0)
        if share is not None:
            body = body.replace(contact_roaming_share=share)
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), s0)
    rng = np.random.default_rng(seed)
    controls = jnp.asarray(rng.uniform(0.0, 25.0, (steps, copies, body.n_cables)), jnp.float32)

    def run(s, c):
        return jax.lax.scan(lambda st, u: (fem.step_batch(body, params, st, u), None), s, c)[0]

    bits = _vector_width(variant)[1]
    opts = None if bits is None else {"xla_cpu_prefer_vector_width": bits}
    fn = jax.jit(run, compiler_options=opts).lower(state, controls).compile()
    res = fn(state, controls).diag.residual
    return fn, state, controls, (float(jnp.max(res)), float(jnp.median(res)))


def ab_parser(doc: str, variants: list) -> argparse.ArgumentParser:
    """The in-process A/B scripts' shared options (``--copies``, ``--variants`` with these
    defaults, ``--steps``, ``--rounds``, ``--out``); ``experiments/ab_trees.py`` adds its own."""
    p = argparse.ArgumentParser(description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--copies", type=int, default=1024)
    p.add_argument("--variants", nargs="+", default=variants)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    return p


def parse_ab_args(p: argparse.ArgumentParser, argv, check=None):
    """Parsed :func:`ab_parser` options; a bad variant or count is one line, exit code 2.
    ``check(variant)`` raises ValueError for a bad variant (default: this script's grammar)."""
    a = p.parse_args(argv)
    try:
        for v in a.variants:
            (check or _parse)(v)
    except ValueError as e:
        p.error(str(e))
    if a.copies < 1 or a.steps < 1 or a.rounds < 1:
        p.error("--copies, --steps and --rounds must be >= 1")
    return a


def time_rounds(fns: dict, rounds: int, steps: int, copies: int) -> dict:
    """Each compiled ``(fn, state, controls, ...)`` of ``fns`` run once per round, in turn,
    for ``rounds`` rounds → µs per copy-step of every run, by key."""
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, (fn, s, c, *_) in fns.items():
            t0 = time.perf_counter()
            fn(s, c).x.block_until_ready()
            times[k].append(1e6 * (time.perf_counter() - t0) / steps / copies)
    return times


def write_result(path, res: dict) -> None:
    """Write an experiment's result as JSON to ``path`` (its folder made), if one is given."""
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=1))


def main(argv=None) -> dict:
    p = ab_parser(__doc__, ["free", "smooth:8", "smooth:0"])
    a = parse_ab_args(p, argv)
    fns = {v: compiled_step(v, a.copies, a.steps) for v in a.variants}
    times = time_rounds(fns, a.rounds, a.steps, a.copies)
    med = {v: float(np.median(t)) for v, t in times.items()}
    free = next((med[v] for v in fns if _parse(v)[0] is None), None)  # the first free one
    res = dict(copies=a.copies, steps=a.steps, rounds=a.rounds,
               device=str(jax.devices()[0].device_kind), variants={})
    for v in fns:
        ratio = med[v] / free if free else None
        r_max, r_med = fns[v][3]
        res["variants"][v] = dict(us_per_copy_step_median=round(med[v], 1),
                                  rounds=[round(t, 1) for t in times[v]],
                                  ratio_to_free=None if ratio is None else round(ratio, 3),
                                  residual_max=r_max, residual_median=r_med)
        print(f"{a.copies} copies  {v:<14} median {med[v]:7.1f} µs per copy-step"
              + ("" if ratio is None else f"  ÷ free {ratio:.3f}")
              + f"  residual {r_max:.1e} / {r_med:.1e} (largest / median)"
              + f"  (rounds {np.round(times[v]).astype(int).tolist()})", flush=True)
    write_result(a.out, res)
    return res


if __name__ == "__main__":
    main()
