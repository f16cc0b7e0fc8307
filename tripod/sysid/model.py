"""The simulated experiment: the scene an :class:`~tripod.sysid.data.Experiment` ran on, its
simulated markers and tensions at given parameter values, their residuals and sensitivities,
and synthetic experiments with known parameters."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem import pipeline
from tripod.fem.cables import embed_points
from tripod.fem.types import PARAM_NAMES, Params, SimConfig
from tripod.robot import scenes
from tripod.sysid.data import CABLE_MODES, DataError, Experiment, default_markers

#: Fittable parameters: (transform, default lower bound, default upper bound).
#: ``log``: bounded in log space (positive quantities); ``lin``: bounded linearly.
PARAM_SPACE = {
    "E": ("log", 100.0, 1.0e6),
    "nu": ("lin", -0.9, 0.49),
    "mass": ("log", 1.0e-3, 100.0),
    "alpha": ("lin", 0.0, 100.0),
    "beta": ("lin", 0.0, 0.05),
    "friction": ("log", 1.0e-3, 50.0),
    "offsets": ("lin", -10.0, 10.0),  # per-cable command offsets (mm or mN), not in Params
}
if set(PARAM_SPACE) != set(PARAM_NAMES) | {"offsets"}:  # a new Params field needs a range
    raise RuntimeError(f"PARAM_SPACE {sorted(PARAM_SPACE)} does not cover {PARAM_NAMES}")


@dataclasses.dataclass(frozen=True)
class Model:
    """A scene prepared for an experiment: body, nominal parameters, reset state, markers.

    ``marker_nodes`` (M, 4) / ``marker_w`` (M, 4): barycentric embedding of the markers.
    """

    scene: object
    experiment: Experiment
    cable_idx: np.ndarray
    marker_nodes: np.ndarray
    marker_w: np.ndarray
    reset: object = None

    @property
    def body(self):
        return self.scene.body


def build_model(e: Experiment, cg_iters: int = 8, max_marker_outside: float = 2.0) -> Model:
    """Build the scene of an experiment (host side; every fit and simulation reuses it)."""
    mode = CABLE_MODES[e.cable_mode]
    if e.scene == "leg":
        sc = scenes.leg_scene(e.mesh, config=SimConfig(dt=e.dt, cg_iters=cg_iters,
                                                       cable_mode=mode))
    else:
        cfg = scenes.ROBOT_CONFIG.replace(dt=e.dt, cg_iters=cg_iters, cable_mode=mode)
        floor = dataclasses.replace(scenes.STUDY_FLOOR,
                                    touchdown_slip_speed=e.touchdown_slip_speed)
        sc = scenes.tripod_scene(e.mesh, config=cfg, floor=floor)
    names = sc.body.cable_names
    unknown = [c for c in e.cable_names if c not in names]
    if unknown:
        raise DataError(f"unknown cables {unknown}; the {e.scene} scene has {list(names)}")
    idx = np.array([names.index(c) for c in e.cable_names], np.int32)
    _, nodes, w, dist = embed_points(np.asarray(sc.mesh.nodes), np.asarray(sc.mesh.tets),
                                     np.asarray(e.marker_rest, float))
    far = np.flatnonzero(dist > max_marker_outside)
    if len(far):
        raise DataError(f"markers {far.tolist()} lie outside the mesh (by "
                        f"{np.round(dist[far], 2).tolist()} mm; limit {max_marker_outside})")
    reset = sc.settled
    if e.initial_velocity is not None:
        dtype = reset.x.dtype
        push = jnp.asarray(e.initial_velocity, dtype) * sc.body.free.T
        reset = reset.replace(v=reset.v + push, contact=jnp.zeros_like(reset.contact))
    return Model(scene=sc, experiment=e, cable_idx=idx, marker_nodes=nodes,
                 marker_w=np.asarray(w, np.asarray(sc.body.rest_x).dtype), reset=reset)


def physical_params(model: Model, values: dict) -> tuple[Params, jnp.ndarray]:
    """Scene parameters with ``values`` substituted (E, nu, mass, alpha, beta, friction) and
    the experiment's gravity; returns ``(params, offsets (C,))``."""
    p = model.scene.params
    dtype = p.E.dtype
    kw = {k: jnp.asarray(values[k], dtype) for k in PARAM_NAMES if k in values}
    p = p.replace(gravity=jnp.asarray(model.experiment.gravity, dtype), **kw)
    off = jnp.asarray(values.get("offsets", np.zeros(len(model.cable_idx))), dtype)
    return p, off


def simulate(model: Model, values: dict):
    """Simulated ``(markers (T, M, 3), tensions (T, C))`` of the experiment at ``values``.

    Offsets add to displacement commands (a cable's zero-length calibration error); in force
    mode they add to the commanded tension. Differentiable in every value.
    """
    e = model.experiment
    body = model.body
    params, off = physical_params(model, values)
    dtype = body.rest_x.dtype
    cmd = jnp.asarray(e.commands, dtype) + off
    full = jnp.zeros((e.n_rows, body.n_cables), dtype).at[:, model.cable_idx].set(cmd)
    s0 = model.reset
    mn = jnp.asarray(model.marker_nodes)
    mw = jnp.asarray(model.marker_w)

    def read(x):
        return jnp.einsum("mk,mkd->md", mw, x[mn])

    if e.kind == "dynamic":
        _, traj = pipeline.rollout(body, params, s0, full)
        return jax.vmap(read)(traj.x), traj.tension[:, model.cable_idx]
    steps = e.ramp_steps + e.hold_steps
    ramp = jnp.minimum(jnp.arange(1, steps + 1, dtype=dtype) / e.ramp_steps, 1.0)
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (e.n_rows,) + a.shape), s0)
    fin, _ = pipeline.rollout(body, params, batch, ramp[:, None, None] * full[None],
                              batched=True, save_every=steps)
    return jax.vmap(read)(fin.x), fin.tension[:, model.cable_idx]


def residuals(model: Model, values: dict, marker_weight: float = 1.0,
              tension_weight: float = 1.0) -> jnp.ndarray:
    """Flat residual vector in units of the measurement noise (times the weights)."""
    e = model.experiment
    mk, ten = simulate(model, values)
    r = [marker_weight * (mk - e.markers).reshape(-1) / e.marker_noise]
    if e.tensions is not None and tension_weight > 0:
        r.append(tension_weight * (ten - e.tensions).reshape(-1) / e.tension_noise)
    return jnp.concatenate(r)


def nominal_values(model: Model) -> dict:
    p = model.scene.params
    out = {k: float(getattr(p, k)) for k in PARAM_NAMES}
    out["offsets"] = np.zeros(len(model.cable_idx))
    return out


def to_host(d: dict) -> dict:
    return {k: (np.asarray(v).tolist() if np.ndim(v) else float(v)) for k, v in d.items()}


def sensitivities(model: Model, values: dict | None = None, names=("E", "nu")) -> dict:
    """RMS sensitivity of markers (mm) and tensions (mN) per unit relative change of each
    parameter (for E, mass, friction: ∂/∂ln p) or per unit change (ν, offsets): a quick
    check of what an experiment can identify."""
    values = dict(values or nominal_values(model))
    out = {}
    for k in names:
        def f(a, k=k):
            v = dict(values)
            v[k] = values[k] * jnp.exp(a) if PARAM_SPACE[k][0] == "log" else values[k] + a
            return simulate(model, v)
        dm, dt = jax.jacfwd(f)(0.0)
        out[k] = dict(markers_mm=float(jnp.sqrt(jnp.mean(dm ** 2))),
                      tensions_mN=float(jnp.sqrt(jnp.mean(dt ** 2))))
    return out


# --------------------------------------------------------------------------------------------
# synthetic data


def synthetic_commands(scene: str, kind: str, n: int, seed: int = 0, mode: str = "displacement",
                       amplitude: float | None = None) -> tuple[tuple, np.ndarray]:
    """Command rows for a synthetic experiment: ``(cable_names, (n, C) array)``.

    Static: single cables, pairs and all three at random amplitudes (distinct equilibria).
    Dynamic: a random piecewise-constant sequence (new levels every 10 steps, so the data
    holds transients and settled phases). Leg: 3 cables; tripod: 9 (``leg{i}_c…``).
    """
    rng = np.random.default_rng(seed)
    if scene == "leg":
        names = ("c090", "c210", "c330")
    else:
        names = tuple(f"leg{i}_c{a}" for i in range(3) for a in ("090", "210", "330"))
    c = len(names)
    amp = amplitude if amplitude is not None else (20.0 if mode == "displacement" else 2.0e4)
    if kind == "static":
        patterns = np.concatenate([np.eye(c), 1 - np.eye(c), np.ones((1, c))])
        rows = patterns[np.arange(n) % len(patterns)] * rng.uniform(0.3, 1.0, (n, 1)) * amp
    else:
        levels = rng.uniform(0.0, amp, (-(-n // 10), c)) * (rng.random((-(-n // 10), c)) < 0.6)
        rows = np.repeat(levels, 10, axis=0)[:n]
    return names, rows


def generate(scene: str = "leg", kind: str = "static", truth: dict | None = None,
             rows: int = 24, noise: float = 0.5, tension_noise: float = 2000.0, seed: int = 0,
             mesh: str | None = None, cable_mode: str = "displacement", dt: float = 0.01,
             gravity=(0.0, 0.0, -9810.0), commands: np.ndarray | None = None,
             with_tensions: bool = True, cg_iters: int = 16, markers=None,
             initial_velocity=None) -> Experiment:
    """Simulate an experiment with known parameters ``truth`` and add Gaussian noise.

    The generating simulator uses ``cg_iters`` (default 16, twice the fit's) so the fit does not
    see its own discretisation of the solver. Returns the :class:`Experiment` (noisy data, the
    truth kept in ``truth``).
    """
    truth = dict(truth or {})
    Params.create(**{k: v for k, v in truth.items() if k in PARAM_NAMES})  # names a bad value
    mesh = mesh or f"{scene}_coarse"
    names, cmds = synthetic_commands(scene, kind, rows, seed, cable_mode)
    if commands is not None:
        cmds = np.asarray(commands, float)
    mr = default_markers(scene) if markers is None else np.asarray(markers, float)
    placeholder = Experiment(scene=scene, mesh=mesh, kind=kind, cable_names=names,
                             commands=cmds, markers=np.zeros((len(cmds), len(mr), 3)),
                             marker_rest=mr, dt=dt, cable_mode=cable_mode,
                             gravity=tuple(gravity), marker_noise=noise,
                             tension_noise=tension_noise,
                             initial_velocity=None if initial_velocity is None
                             else tuple(float(v) for v in initial_velocity))
    model = build_model(placeholder, cg_iters=cg_iters)
    vals = nominal_values(model)
    vals.update(truth)
    mk, ten = jax.jit(lambda: simulate(model, vals))()
    mk, ten = np.asarray(mk, float), np.asarray(ten, float)
    if not (np.all(np.isfinite(mk)) and np.all(np.isfinite(ten))):
        raise pipeline.SimulationError("the synthetic experiment diverged")
    rng = np.random.default_rng(seed + 1)
    mk = mk + rng.normal(0.0, noise, mk.shape)
    ten = ten + rng.normal(0.0, tension_noise, ten.shape)
    return dataclasses.replace(placeholder, markers=mk,
                               tensions=ten if with_tensions else None,
                               truth=to_host({k: vals[k] for k in vals}))
