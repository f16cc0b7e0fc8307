"""``python -m tripod.bench`` (``tripod-bench``): throughput of the FEM step; prints and writes
JSON.

For each mesh, solver variant and number of copies it times ``step_batch`` under ``jit`` after a
warm-up (compile time reported apart) and reports:

* ``env_steps_per_s`` — copies × steps per second (one env-step = one 0.01 s step of one copy),
* ``element_iterations_per_s`` — tetrahedra × CG iterations × copies per second (the hot loop),
* ``us_per_copy_step`` and ``ns_per_element_iteration`` — cost per copy and per element,
* ``residual_max`` / ``residual_median``, ``cable_error_max_mm``, ``cg_iterations_max`` and
  ``friction_excess_max`` — the last step's diagnostics over the copies
  (:class:`tripod.fem.Diagnostics`): how converged the CG count left the solve, how many
  iterations its solves took, and how much floor friction left Coulomb's cone.

Scenes: the leg (fixed top, 3 cables) and the whole tripod (9 cables), free-falling or, with
``--floor``, standing on the floor with contact and friction (the full robot scene of
:func:`tripod.robot.scenes.tripod_scene`, from its settled state).
Random cable commands, new uniform values in 0..25 mm every step, reached at most at
``--max-cable-speed`` (default 500 mm/s; without a limit such jumps invert elements of the free
robot). The same command runs unchanged on a GPU.

Examples::

    python -m tripod.bench                       # default sweep → runs/bench/bench-<host>.json
    python -m tripod.bench --quick               # a small sweep for a smoke check
    python -m tripod.bench --meshes tripod_coarse --copies 256 1024 --tangents element warped
    python -m tripod.bench --floor --meshes tripod_coarse --copies 1024 --tangents element \
        --floor-passes 1 --max-cable-tension 0 --cg-iters 2   # a cheaper solver variant
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from tripod import fem
from tripod.cli.common import ArgumentParser, add_common, guard
from tripod.fem import fused
from tripod.fem.contact import FRICTION_MODELS
from tripod.fem.types import ELEMENT_KERNELS
from tripod.robot.scenes import ANCHOR_RADIUS, LEG_MASS, robot_config, study_floor, tripod_scene

PROG = "python -m tripod.bench"


def _machine() -> dict:
    dev = jax.devices()[0]
    info = {"platform": dev.platform, "device": dev.device_kind, "jax": jax.__version__,
            "host": platform.node(), "cpu": platform.processor() or platform.machine(),
            # malloc on huge pages or not: no change in the bench's scans of steps, 1.2x in
            # a loop of one jitted step per call (experiments/README.md, page faults)
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}
    try:
        info["cpu_count"] = os.cpu_count()
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def _scene(mesh_name: str, cfg, floor: bool = False, floor_passes: int = 2,
           max_cable_tension: float | None | str = "scene",
           friction_model: str | None = None, roaming_slots: int | None = None,
           roaming_share: float | None = None):
    """(body, params, initial state) of the benchmarked scene."""
    if floor and not mesh_name.startswith("leg"):
        fl = study_floor(floor_passes, friction_model)
        if max_cable_tension == "scene":
            max_cable_tension = robot_config(fl.friction_model).max_cable_tension
        sc = tripod_scene(mesh_name, config=cfg.replace(max_cable_tension=max_cable_tension),
                          floor=fl, roaming_slots=roaming_slots, roaming_share=roaming_share,
                          dtype=jnp.float32)
        return sc.body, sc.params, sc.settled

    mesh = fem.load_mesh(mesh_name)
    if mesh_name.startswith("leg"):
        params = fem.Params.create(mass=LEG_MASS, dtype=jnp.float32)
        body = fem.make_body(mesh, fixed="leg_top", config=cfg, params=params,
                             anchor_radius=ANCHOR_RADIUS, dtype=jnp.float32)
    else:
        params = fem.Params.create(dtype=jnp.float32)
        body = fem.make_body(mesh, config=cfg, params=params, anchor_radius=ANCHOR_RADIUS,
                             dtype=jnp.float32)
    return body, params, fem.init_state(body)


def bench_one(mesh_name: str, copies: int, tangent: str, cg_iters: int, steps: int,
              repeats: int = 3, max_cable_speed: float | None = 500.0,
              floor: bool = False, floor_passes: int = 2,
              max_cable_tension: float | None | str = "scene",
              friction_model: str | None = None, roaming_slots: int | None = None,
              roaming_share: float | None = None, element_kernel: str = "auto") -> dict:
    """Time ``steps`` jitted steps (one ``lax.scan``) for ``copies`` copies; best of repeats.

    ``floor_passes`` (contact solves per step: 2 = projected friction, the scene default; 1 =
    lagged friction), ``friction_model`` (``Floor.friction_model``; None: chosen by the
    passes) and ``max_cable_tension`` (mN, None = no limit and no clamp re-solve, ``"scene"``
    = the scene's for the friction model), ``roaming_slots`` and ``roaming_share`` (None: the
    scene's) set the floor scene's solver variant; they are ignored without ``floor``.
    ``element_kernel`` is ``SimConfig.element_kernel`` (the record names the kernel it ran:
    ``"auto"`` resolved).
    """
    cfg = fem.SimConfig(tangent=tangent, cg_iters=cg_iters, max_cable_speed=max_cable_speed,
                        element_kernel=element_kernel)
    body, params, s0 = _scene(mesh_name, cfg, floor, floor_passes, max_cable_tension,
                              friction_model, roaming_slots, roaming_share)
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (copies,) + a.shape), s0)
    rng = np.random.default_rng(0)
    controls = jnp.asarray(rng.uniform(0, 25, (steps, copies, body.n_cables)), jnp.float32)

    @jax.jit
    def run(state, controls):
        def f(s, u):
            return fem.step_batch(body, params, s, u), None

        return jax.lax.scan(f, state, controls)[0]

    t0 = time.perf_counter()
    out = run(state, controls)
    out.x.block_until_ready()
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(state, controls)
        out.x.block_until_ready()
        best = min(best, time.perf_counter() - t0)
    finite = bool(jnp.all(jnp.isfinite(out.x)))
    per_step = best / steps
    elem_it = body.n_tets * cg_iters * copies / per_step
    return {
        "mesh": mesh_name, "n_nodes": body.n_nodes, "n_tets": body.n_tets,
        "n_cables": body.n_cables, "floor": body.config.floor is not None,
        "contact_slots": body.contact_slots,
        "contact_roaming_slots": body.contact_roaming_slots,
        "contact_roaming_share": body.contact_roaming_share,
        "contact_passes": body.config.floor.passes if body.config.floor is not None else None,
        "friction_model": (body.config.floor.friction_model if body.config.floor is not None
                           else None),
        "max_cable_tension_mN": body.config.max_cable_tension,
        "copies": copies, "tangent": tangent,
        "element_kernel": fused.resolve(element_kernel),
        "cg_iters": cg_iters,
        "max_cable_speed_mm_s": max_cable_speed,
        "preconditioner": ("dense" if body.dense_precond else "two_level"
                           if body.precond_coarse.shape[1] else "block_jacobi"),
        "steps_timed": steps, "compile_plus_first_run_s": round(compile_s, 3),
        "s_per_batch_step": per_step, "env_steps_per_s": copies / per_step,
        "element_iterations_per_s": elem_it, "us_per_copy_step": 1e6 * per_step / copies,
        "ns_per_element_iteration": 1e9 / elem_it, "finite": finite,
        # the last step's solver diagnostics over the copies (see fem.Diagnostics)
        "residual_max": float(jnp.max(out.diag.residual)),
        "residual_median": float(jnp.median(out.diag.residual)),
        "cable_error_max_mm": float(jnp.max(out.diag.cable_error)),
        "cg_iterations_max": float(jnp.max(out.diag.cg_iterations)),
        "friction_excess_max": float(jnp.max(out.diag.friction_excess)),
    }


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("--meshes", nargs="+", default=["leg_coarse", "tripod_coarse"])
    p.add_argument("--copies", nargs="+", type=int, default=[1, 64, 256, 1024])
    p.add_argument("--tangents", nargs="+", default=["element", "warped"])
    p.add_argument("--cg-iters", type=int, default=4)
    p.add_argument("--element-kernel", choices=ELEMENT_KERNELS, default="auto",
                   help="SimConfig.element_kernel: 'fused' runs the corotational element's "
                        "products as one C++ pass (CPU; needs a C++ compiler), 'xla' as JAX "
                        "code, 'auto' (default) fused where it builds")
    p.add_argument("--steps", type=int, default=10, help="steps per timed run")
    p.add_argument("--max-cable-speed", type=float, default=500.0,
                   help="actuator speed limit (mm/s) for the random commands; 0 = none")
    p.add_argument("--floor", action="store_true",
                   help="tripod meshes stand on the floor (contact, friction) from rest")
    p.add_argument("--floor-passes", type=int, choices=(1, 2), default=2,
                   help="contact solves per step on the floor (2: projected friction, the "
                        "scene default; 1: lagged friction, one solve)")
    p.add_argument("--friction-model", choices=FRICTION_MODELS, default=None,
                   help="floor friction model (default: by --floor-passes; 'smooth' is one "
                        "solve with penalty contact and regularised friction)")
    p.add_argument("--max-cable-tension", type=float, default=None,
                   help="actuator force limit (mN) of the floor scene; 0 = none (no clamp "
                        "re-solve); default: the scene's for the friction model")
    p.add_argument("--roaming-slots", type=int, default=None,
                   help="preconditioner slots per copy for floor contacts off the feet "
                        "(default: the scene's, 8 for the smooth contact)")
    p.add_argument("--roaming-share", type=float, default=None,
                   help="share of the copies those slots are built for, in (0, 1] (default: "
                        "the scene's, 1/32 for the smooth contact; 1: every copy)")
    p.add_argument("--quick", action="store_true", help="1 and 64 copies, leg only")
    add_common(p, out=None, seed=False, out_help="JSON path (default runs/bench/bench-<dev>.json)")
    return p


def run(argv=None) -> Path:
    """Benchmark; returns the JSON path."""
    p = parser()
    a = p.parse_args(argv)
    if min(a.copies) < 1 or a.steps < 1 or a.cg_iters < 1:
        p.error("--copies, --steps and --cg-iters must be >= 1")
    if a.roaming_slots is not None and a.roaming_slots < 0:
        p.error(f"--roaming-slots must be >= 0, got {a.roaming_slots}")
    if a.roaming_share is not None and not 0.0 < a.roaming_share <= 1.0:
        p.error(f"--roaming-share must be in (0, 1], got {a.roaming_share}")
    for m in a.meshes:  # a bad mesh name stops here, before any timing
        fem.load_mesh(m)
    if a.quick:
        a.meshes, a.copies, a.tangents = ["leg_coarse"], [1, 64], ["element"]
    machine = _machine()
    rows = []
    jobs = [(m, c, t) for m in a.meshes for t in a.tangents for c in a.copies]
    print(f"device: {machine['device']} ({machine['platform']}), cpu: {machine.get('cpu')}")
    print(f"{'mesh':14s} {'tets':>6s} {'tangent':8s} {'copies':>6s} {'env-steps/s':>12s} "
          f"{'Melem-it/s':>11s} {'us/copy-step':>12s} {'compile s':>9s} {'residual':>9s} "
          f"{'CG its':>6s}")
    for mesh, copies, tangent in tqdm(jobs, desc="bench", leave=False, disable=a.no_progress):
        r = bench_one(mesh, copies, tangent, a.cg_iters, a.steps,
                      max_cable_speed=a.max_cable_speed or None, floor=a.floor,
                      floor_passes=a.floor_passes,
                      max_cable_tension=("scene" if a.max_cable_tension is None
                                         else a.max_cable_tension or None),
                      friction_model=a.friction_model, roaming_slots=a.roaming_slots,
                      roaming_share=a.roaming_share, element_kernel=a.element_kernel)
        rows.append(r)
        tqdm.write(f"{mesh:14s} {r['n_tets']:6d} {tangent:8s} {copies:6d} "
                   f"{r['env_steps_per_s']:12.0f} {r['element_iterations_per_s'] / 1e6:11.2f} "
                   f"{r['us_per_copy_step']:12.1f} {r['compile_plus_first_run_s']:9.1f} "
                   f"{r['residual_max']:9.1e} {r['cg_iterations_max']:6.0f}"
                   + ("" if r["finite"] else "  NON-FINITE STATE"))
    out = Path(a.out) if a.out else Path("runs/bench") / (
        f"bench-{machine['platform']}-{machine['device'].replace(' ', '_')}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d %H:%M"),
                               "args": vars(a), "results": rows}, indent=1))
    print(f"wrote {out}")
    bad = [f"{r['mesh']}/{r['tangent']}/{r['copies']}" for r in rows if not r["finite"]]
    if bad:  # a throughput of a diverged run is no number: say so, and fail
        raise fem.SimulationError(f"the state went non-finite in {', '.join(bad)} "
                                  f"(results written to {out}, marked finite=false)")
    return out


main = guard(PROG)(run)
