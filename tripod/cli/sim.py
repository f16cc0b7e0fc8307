"""``python -m tripod.sim`` (``tripod-sim``): run a scene and write its results.

The default run drives the single-leg scene through a cable pattern: each cable in turn is pulled
to ``--amplitude`` mm and released (a circling tip), then all three together. It writes a run
folder ``runs/sim-<scene>-<time>/`` with

* ``config.json``  — every setting (scene, mesh, solver config, parameters, pattern),
* ``trajectory.npz`` — times (T,), commands (T, C), node positions (T', N, 3), tip (T, 3),
  cable tensions (T, C), element connectivity,
* ``summary.json`` — tip excursion, cable-length errors, the solver's residuals (largest and
  median relative residual, largest cable length error), wall time, steps/s,
* ``leg.png`` — tip path and cable commands/tensions over time,
* ``vtk/step_*.vtu`` (+ ``series.vtu.series``) — the deforming mesh for ParaView (``--vtk-every``).

A recorded command sequence replaces the pattern with ``--commands FILE`` (``.npy``/``.npz``
array ``commands`` of shape (T, C), or a CSV with one column per cable named as the cables).

``--scene tripod`` runs the whole robot on the floor from its settled state, driven by the
scripted gait (:mod:`tripod.robot.gait`, its tuned parameters for ``--direction`` in degrees) or by
``--commands``; it writes the same files plus the platform pose over time (position,
roll/pitch/yaw, velocities) in ``trajectory.npz`` and ``walk.png`` (a filmstrip of side
views and the platform path seen from above). ``--video`` adds ``walk.gif``, the deforming
robot in perspective over the floor with the platform's trace (:mod:`tripod.robot.video`).
Examples::

    python -m tripod.sim                                  # the leg's cable pattern
    python -m tripod.sim --scene tripod --direction 90 --steps 1000 --video
    python -m tripod.sim --commands recorded.csv --out runs/replay
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import meshio
import numpy as np
from tqdm.auto import tqdm

from tripod import fem
from tripod.cli.common import ArgumentParser, add_common, guard
from tripod.fem import cables as cab
from tripod.fem.mesh import boundary_faces
from tripod.fem.operators import to_internal
from tripod.robot.gait import gait_commands, tuned_gait
from tripod.robot.scenes import ROBOT_CONFIG, leg_scene, tripod_scene
from tripod.robot.video import write_walk_gif

PROG = "python -m tripod.sim"


def leg_pattern(steps: int, amplitude: float, dt: float) -> np.ndarray:
    """(T, 3) shortenings (mm): pull each cable in turn (smooth bumps), then all three."""
    t = np.arange(steps) * dt
    period = steps * dt / 4.0
    out = np.zeros((steps, 3))
    for k in range(3):
        phase = (t - k * period) / period
        bump = np.where((phase >= 0) & (phase < 1), np.sin(np.pi * np.clip(phase, 0, 1)) ** 2, 0)
        out[:, k] = amplitude * bump
    phase = (t - 3 * period) / period
    out += (amplitude * np.where(phase >= 0, np.sin(np.pi * np.clip(phase, 0, 1)) ** 2, 0)
            )[:, None]
    return out


def load_commands(path: str | Path, cable_names) -> np.ndarray:
    """Read a (T, C) command sequence from .npy/.npz/.csv; clear errors for bad files."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"command file not found: {path}")
    if path.suffix == ".npy":
        arr = np.load(path)
    elif path.suffix == ".npz":
        with np.load(path) as z:
            if "commands" not in z:
                raise ValueError(f"{path} has no array 'commands' (has {list(z.keys())})")
            arr = z["commands"]
    elif path.suffix == ".csv":
        with open(path) as f:
            rows = list(csv.DictReader(f))
        missing = [c for c in cable_names if rows and c not in rows[0]]
        if not rows or missing:
            raise ValueError(f"{path}: needs one column per cable {list(cable_names)}; "
                             f"missing {missing or 'all rows'}")
        arr = np.array([[float(r[c]) for c in cable_names] for r in rows])
    else:
        raise ValueError(f"unsupported command file type {path.suffix!r} (.npy, .npz, .csv)")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != len(cable_names):
        raise ValueError(f"commands must be (T, {len(cable_names)}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: commands contain NaN or inf")
    return arr


def write_vtu_series(folder: Path, nodes_t: np.ndarray, tets: np.ndarray, times: np.ndarray):
    """One .vtu per saved frame plus a ParaView ``.series`` index."""
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for k, (x, t) in enumerate(zip(nodes_t, times, strict=True)):
        name = f"step_{k:05d}.vtu"
        meshio.write(folder / name, meshio.Mesh(x, [("tetra", tets)],
                                                point_data={"displacement": x - nodes_t[0]}))
        files.append({"name": name, "time": float(t)})
    (folder / "series.vtu.series").write_text(json.dumps({"file-series-version": "1.0",
                                                          "files": files}))


def plot_leg(path: Path, times, tip, commands, tension, cable_names):
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    d = tip - tip[0]
    ax[0].plot(d[:, 0], d[:, 1])
    ax[0].set(xlabel="tip x (mm)", ylabel="tip y (mm)", title="tip path (top view)",
              aspect="equal")
    for k, n in enumerate(cable_names):
        ax[1].plot(times, commands[:, k], label=n)
        ax[2].plot(times, tension[:, k] / 1e3, label=n)
    ax[1].set(xlabel="time (s)", ylabel="shortening (mm)", title="cable commands")
    ax[2].set(xlabel="time (s)", ylabel="tension (N)", title="cable tensions")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("--scene", default="leg", choices=["leg", "tripod"], help="scene to run")
    p.add_argument("--mesh", default=None,
                   help="mesh name or path (default leg_coarse / tripod_coarse)")
    p.add_argument("--steps", type=int, default=None,
                   help="steps of 0.01 s (default 400 leg / 1000 tripod)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="leg pattern shortening (mm, default 10); tripod: gait bend amplitude "
                        "(default: the tuned gait's)")
    p.add_argument("--direction", type=float, default=0.0, help="tripod gait direction (deg)")
    p.add_argument("--commands", help="recorded (T, C) commands (.npy/.npz/.csv)")
    p.add_argument("--cable-mode", default="two_sided", choices=["two_sided", "pull_only"])
    p.add_argument("--cg-iters", type=int, default=4)
    p.add_argument("--vtk-every", type=int, default=20, help="VTU frame interval (0: none)")
    p.add_argument("--video", action="store_true", help="also write walk.gif (an animation)")
    p.add_argument("--video-every", type=int, default=10, help="steps per video frame")
    add_common(p, out="runs", seed=False, progress=True,
               out_help="parent folder of the run folder (default runs)")
    return p


def _setup(a):
    """(scene, commands (T, C), gait params or None) of the parsed arguments."""
    if a.scene == "leg":
        cfg = fem.SimConfig(cable_mode=a.cable_mode, cg_iters=a.cg_iters)
        scene = leg_scene(a.mesh, config=cfg)
    else:
        cfg = ROBOT_CONFIG.replace(cable_mode=a.cable_mode, cg_iters=a.cg_iters)
        scene = tripod_scene(a.mesh, config=cfg, dtype=jnp.float32)
    gp = None
    if a.commands:
        commands = load_commands(a.commands, scene.body.cable_names)
    elif a.scene == "leg":
        a.amplitude = 10.0 if a.amplitude is None else a.amplitude
        commands = leg_pattern(a.steps, a.amplitude, cfg.dt)
    else:
        gp = tuned_gait(a.direction)
        if a.amplitude is not None:
            gp = dataclasses.replace(gp, amplitude=a.amplitude)
        commands = gait_commands(scene.body.cable_names, a.steps, gp)
    return scene, commands, gp


def _simulate(scene, state, commands, keep_v: bool, progress: bool, chunk: int = 50):
    """Roll out ``commands`` in compiled chunks → (x (T, N, 3), v or None, tensions (T, C),
    diagnostics (T, 2): relative residual, cable length error (mm), wall seconds)."""
    body, params = scene.body, scene.params
    run_chunk = jax.jit(lambda s, u: fem.rollout(body, params, s, u, save_every=1))
    xs, vs, tens, diags = [], [], [], []
    cmds = jnp.asarray(commands, body.rest_x.dtype)
    steps = len(commands)
    t0 = time.perf_counter()
    with tqdm(total=steps, desc="simulating", unit="step", disable=not progress) as bar:
        for start in range(0, steps, chunk):
            u = cmds[start:start + chunk]
            if len(u) < chunk:  # pad the last chunk (same compiled shape), drop the extra
                u = jnp.concatenate([u, jnp.repeat(u[-1:], chunk - len(u), 0)])
            state_next, traj = run_chunk(state, u)
            n = min(chunk, steps - start)
            xs.append(np.asarray(traj.x[:n]))
            if keep_v:
                vs.append(np.asarray(traj.v[:n]))
            tens.append(np.asarray(traj.tension[:n]))
            diags.append(np.stack([np.asarray(traj.diag.residual[:n]),
                                   np.asarray(traj.diag.cable_error[:n]),
                                   np.asarray(traj.diag.cg_iterations[:n]),
                                   np.asarray(traj.diag.friction_excess[:n])], 1))
            state = state_next if n == chunk else jax.tree_util.tree_map(
                lambda a, n=n: a[n - 1], traj)
            bar.update(n)
    wall = time.perf_counter() - t0
    x_all = np.concatenate(xs)
    fem.check_finite(fem.State(x=x_all, v=x_all, t=None, tension=None, contact=None))
    return (x_all, np.concatenate(vs) if keep_v else None, np.concatenate(tens),
            np.concatenate(diags), wall)


def run(argv=None) -> Path:
    """Simulate; returns the run folder."""
    p = parser()
    a = p.parse_args(argv)
    a.mesh = a.mesh or f"{a.scene}_coarse"
    if a.steps is None:
        a.steps = 400 if a.scene == "leg" else 1000
    if a.steps < 1 or a.cg_iters < 1 or a.vtk_every < 0 or a.video_every < 1:
        p.error("--steps, --cg-iters and --video-every must be >= 1, --vtk-every >= 0")
    scene, commands, gp = _setup(a)
    body, params, cfg = scene.body, scene.params, scene.body.config
    steps = len(commands)
    run_dir = Path(a.out) / f"sim-{a.scene}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {"scene": a.scene, "mesh": a.mesh, "steps": steps, "amplitude_mm": a.amplitude,
              "direction_deg": a.direction, "gait": dataclasses.asdict(gp) if gp else None,
              "commands_file": a.commands, "sim_config": dataclasses.asdict(cfg),
              "params": {k: np.asarray(v).tolist() for k, v in
                         dataclasses.asdict(params).items()},
              "n_nodes": body.n_nodes, "n_tets": body.n_tets, "cables": body.cable_names,
              "device": str(jax.devices()[0])}
    (run_dir / "config.json").write_text(json.dumps(config, indent=1))
    print(f"scene {a.scene}: {body.n_nodes} nodes, {body.n_tets} tets, {steps} steps "
          f"on {jax.devices()[0].platform} → {run_dir}")
    state = scene.settled if a.scene == "tripod" else fem.init_state(body)
    x_all, v_all, tension, diag, wall = _simulate(scene, state, commands, a.scene == "tripod",
                                                  not a.no_progress)
    solver = {"max_solver_residual": float(diag[:, 0].max()),
              "median_solver_residual": float(np.median(diag[:, 0])),
              "max_cable_length_error_mm": float(diag[:, 1].max()),
              "mean_cg_iterations_per_step": float(diag[:, 2].mean()),
              "max_cg_iterations_per_step": float(diag[:, 2].max()),
              "max_friction_excess": float(diag[:, 3].max())}
    every = a.vtk_every if a.vtk_every > 0 else 50
    times = (np.arange(steps) + 1) * cfg.dt
    if a.video:
        ks = np.arange(0, steps, a.video_every)
        trace = (np.asarray(scene.pose(jnp.asarray(x_all[ks])).position) if a.scene == "tripod"
                 else x_all[ks][:, body.node_set(scene.readout)].mean(1))
        floor = cfg.floor
        write_walk_gif(run_dir / "walk.gif", np.asarray(body.tets), x_all[ks], times[ks],
                       floor_level=None if floor is None else float(floor.level), trace=trace,
                       title=f"{a.scene}")
    if a.scene == "tripod":
        return _finish_tripod(run_dir, scene, commands, x_all, v_all, tension, every, wall,
                              a.vtk_every, state, solver)
    return _finish_leg(run_dir, scene, commands, x_all, tension, every, wall, a.vtk_every,
                       solver)


def _finish_leg(run, scene, commands, x_all, tension, every, wall, vtk_every, solver):
    body = scene.body
    steps = len(commands)
    tip_idx = body.node_set(scene.readout)
    tip = np.concatenate([np.asarray(body.rest_x)[tip_idx].mean(0)[None],
                          x_all[:, tip_idx].mean(1)])[1:]
    times = (np.arange(steps) + 1) * body.config.dt
    length, _ = cab.lengths_and_tangents(to_internal(jnp.asarray(x_all[-1:])),
                                         body.cable_nodes, body.cable_w, body.cable_seg)
    final_err = np.asarray(length[:, 0]) - (np.asarray(body.cable_rest) - commands[-1])
    saved = x_all[::every]
    np.savez_compressed(run / "trajectory.npz", times=times, commands=commands,
                        positions=saved, positions_every=every, tip=tip, tension=tension,
                        tets=np.asarray(body.tets), rest=np.asarray(body.rest_x))
    if vtk_every > 0:
        write_vtu_series(run / "vtk", saved, np.asarray(body.tets), times[::every])
    plot_leg(run / "leg.png", times, tip, commands, tension, body.cable_names)
    d = tip - np.asarray(body.rest_x)[tip_idx].mean(0)
    summary = {"steps": steps, "wall_s_including_compile": wall, "steps_per_s": steps / wall,
               "max_tip_lateral_mm": float(np.hypot(d[:, 0], d[:, 1]).max()),
               "max_tip_rise_mm": float(d[:, 2].max()),
               "final_cable_length_error_mm": final_err.tolist(),
               "max_tension_N": float(np.abs(tension).max() / 1e3), **solver}
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    return run


def _finish_tripod(run, scene, commands, x_all, v_all, tension, every, wall, vtk_every, s0,
                   solver):
    body = scene.body
    dt = body.config.dt
    steps = len(commands)
    times = (np.arange(steps) + 1) * dt
    pose = scene.pose(jnp.asarray(x_all), jnp.asarray(v_all))
    pos, rpy = np.asarray(pose.position), np.asarray(pose.rpy)
    p0 = np.asarray(scene.pose(scene.settled.x).position)
    saved = x_all[::every]
    np.savez_compressed(run / "trajectory.npz", times=times, commands=commands,
                        positions=saved, positions_every=every, tension=tension,
                        platform_position=pos, platform_rpy=rpy,
                        platform_velocity=np.asarray(pose.velocity),
                        platform_angular_velocity=np.asarray(pose.angular_velocity),
                        tets=np.asarray(body.tets), rest=np.asarray(body.rest_x))
    if vtk_every > 0:
        write_vtu_series(run / "vtk", saved, np.asarray(body.tets), times[::every])
    plot_walk(run / "walk.png", scene, saved, times[::every], pos, p0)
    d = pos[-1] - p0
    floor = body.config.floor
    summary = {"steps": steps, "wall_s_including_compile": wall, "steps_per_s": steps / wall,
               "displacement_mm": d.tolist(), "distance_mm": float(np.hypot(d[0], d[1])),
               "heading_deg": float(np.degrees(np.arctan2(d[1], d[0]))),
               "max_abs_roll_deg": float(np.degrees(np.abs(rpy[:, 0]).max())),
               "max_abs_pitch_deg": float(np.degrees(np.abs(rpy[:, 1]).max())),
               "final_yaw_deg": float(np.degrees(rpy[-1, 2])),
               "max_penetration_mm": float(max(0.0, -float(floor.gap(x_all).min()))),
               "fell": bool(np.degrees(np.abs(rpy[:, :2]).max()) > 40.0),
               "max_tension_N": float(np.abs(tension).max() / 1e3), **solver}
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    return run


def plot_walk(path: Path, scene, frames, frame_times, pos, p0, n_shots: int = 6):
    """Filmstrip of side views (x–z) at evenly spaced frames, and the top-view path."""
    faces = boundary_faces(np.asarray(scene.body.tets))
    shots = np.linspace(0, len(frames) - 1, n_shots).astype(int)
    fig = plt.figure(figsize=(3 * n_shots, 6.5))
    for j, k in enumerate(shots):
        ax = fig.add_subplot(2, n_shots, j + 1)
        x = frames[k]
        ax.triplot(x[:, 0], x[:, 2], faces, lw=0.2, color="tab:blue")
        ax.axhline(scene.body.config.floor.level, color="k", lw=1)
        ax.set(title=f"t = {frame_times[k]:.1f} s", xlim=(-250, 250), ylim=(-210, 80),
               aspect="equal", xlabel="x (mm)")
    ax = fig.add_subplot(2, 1, 2)
    ax.plot(pos[:, 0] - p0[0], pos[:, 1] - p0[1])
    ax.plot([0], [0], "go", label="start")
    ax.plot([pos[-1, 0] - p0[0]], [pos[-1, 1] - p0[1]], "rs", label="end")
    ax.set(xlabel="x (mm)", ylabel="y (mm)", title="platform path (top view)", aspect="equal")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


main = guard(PROG)(run)
