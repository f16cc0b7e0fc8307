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
from tripod.fem.xla import SYSID_COMPILER_OPTIONS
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
    # nuisance parameters of one experiment, not in Params (see NUISANCE)
    "offsets": ("lin", -10.0, 10.0),
    "frame_rotation": ("lin", -3.0, 3.0),
    "frame_translation": ("lin", -5000.0, 5000.0),
    "time_shift": ("lin", -0.1, 0.1),
    "marker_offsets": ("lin", -20.0, 20.0),
}

#: Per-experiment nuisance parameters (in a fit of several experiments each has its own):
#: ``offsets`` (C,) cable command offsets (mm, or mN in force mode: a zero-length
#: calibration error); ``frame_rotation`` (3,) rotation vector (rad) and
#: ``frame_translation`` (3,) (mm) of the rigid map from the robot's frame to the camera's
#: (measured = R x + p); ``time_shift`` (s): the marker clock's offset (marker sample at
#: time t shows the body at command time t + time_shift; needs ``marker_times``);
#: ``marker_offsets`` (M, 3) (mm, robot frame): each marker's placement error, the true
#: attachment point minus the one the setup states (to first order in the body's rotation).
#: With a fitted camera frame, a common shift of all markers is the frame's translation, and
#: part of a common rotation goes into the frame's rotation (the prior on the offsets,
#: ``FitConfig.marker_offset_prior``, picks the split): compare fitted frames with care.
NUISANCE = ("offsets", "frame_rotation", "frame_translation", "time_shift", "marker_offsets")
#: The nuisance parameters that act on the simulated tracks, not on the simulation
#: (:func:`observe`): their Jacobian columns need no tangent through the rollout.
OBSERVATION = ("frame_rotation", "frame_translation", "time_shift", "marker_offsets")

if set(PARAM_SPACE) != set(PARAM_NAMES) | set(NUISANCE):  # a new Params field needs a range
    raise RuntimeError(f"PARAM_SPACE {sorted(PARAM_SPACE)} does not cover {PARAM_NAMES}")


def compile_fn(fun):
    """``jax.jit`` with the system identification programs' compiler options
    (:data:`tripod.fem.xla.SYSID_COMPILER_OPTIONS`: clear of a YNNPACK crash)."""
    return jax.jit(fun, compiler_options=SYSID_COMPILER_OPTIONS)


def param_shape(name: str, n_cables: int, n_markers: int) -> tuple:
    """Shape of a fittable parameter's value (``()`` for a scalar)."""
    return {"offsets": (n_cables,), "frame_rotation": (3,), "frame_translation": (3,),
            "marker_offsets": (n_markers, 3)}.get(name, ())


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

    def shape(self, name: str) -> tuple:
        """Shape of parameter ``name``'s value in this experiment (:func:`param_shape`)."""
        return param_shape(name, len(self.cable_idx), len(self.marker_nodes))


def build_model(e: Experiment, cg_iters: int = 16, max_marker_outside: float = 2.0,
                material: str = "corotational", dtype=None) -> Model:
    """Build the scene of an experiment (host side; every fit and simulation reuses it).

    ``material`` is the model's constitutive law (``SimConfig.material``); a fit uses the
    default corotational one, data may be generated with another to measure model mismatch.
    ``dtype``: the simulation's float type (default JAX's: float32 unless x64 is enabled).
    ``cg_iters`` 16: at ν ≈ 0.39 the solve with 8 biased a fitted E by 4 % (E 5,495 fitted as
    5,721 ± 31 on data simulated with 16; with 16 against data with 32: 5,509 ± 29).
    """
    mode = CABLE_MODES[e.cable_mode]
    # the fits push forward-mode tangents through the rollouts: stacked element fields
    # (SimConfig.element_layout; a 24-row static rollout's JVP: 13.1 → 0.68 s)
    if e.scene == "leg":
        sc = scenes.leg_scene(e.mesh, config=SimConfig(dt=e.dt, cg_iters=cg_iters,
                                                       cable_mode=mode, material=material,
                                                       element_layout="stacked"),
                              dtype=dtype)
    else:
        cfg = scenes.robot_config(e.friction_model).replace(
            dt=e.dt, cg_iters=cg_iters, cable_mode=mode, material=material,
            element_layout="stacked")
        floor = dataclasses.replace(scenes.study_floor(model=e.friction_model),
                                    touchdown_slip_speed=e.touchdown_slip_speed)
        sc = scenes.tripod_scene(e.mesh, config=cfg, floor=floor, dtype=dtype)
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
    """Simulated ``(markers (S, M, 3), tensions (T, C))`` of the experiment at ``values``, as
    the experiment measured them: at its marker times and in its camera frame when those are
    part of it (see :data:`NUISANCE`).

    Offsets add to displacement commands (a cable's zero-length calibration error); in force
    mode they add to the commanded tension. Differentiable in every value.
    """
    mk, ten = simulate_raw(model, values)
    return observe(model, values, mk), ten


def simulate_raw(model: Model, values: dict):
    """The simulation itself: markers (rows, M, 3) after each row, in the robot's frame at the
    stated marker positions, and tensions (rows, C). Depends on no :data:`OBSERVATION`
    parameter."""
    e = model.experiment
    return simulate_with(model, values, e.commands, e.gravity)


def observe(model: Model, values: dict, mk, times=None):
    """What the lab records of simulated markers ``mk`` (rows, M, 3): each marker moved by its
    placement error (``marker_offsets``), sampled at the marker clock's times (``times``,
    default the experiment's ``marker_times``; shifted by ``time_shift``) and mapped into the
    camera frame. The :data:`OBSERVATION` parameters act here only."""
    times = model.experiment.marker_times if times is None else times
    if times is not None:
        mk = _at_times(model, values, mk, times)
    if "marker_offsets" in values:
        mk = mk + jnp.asarray(values["marker_offsets"], mk.dtype)
    return _to_camera(values, mk)


def simulation_index(layout) -> np.ndarray:
    """Entries of a flat parameter vector laid out as ``layout`` [(name, shape), …] that the
    simulation depends on (every name but the :data:`OBSERVATION` ones): the ``sim_idx`` of
    :func:`jacobian`."""
    sizes = [int(np.prod(shape)) for _, shape in layout]
    starts = np.cumsum([0] + sizes)
    return np.concatenate([np.arange(starts[i], starts[i + 1])
                           for i, (k, _) in enumerate(layout) if k not in OBSERVATION]
                          + [np.zeros(0, int)])


def jacobian(sim, post, z, sim_idx):
    """``(r, J (n, p))`` of ``r(z) = post(z, sim(z))`` by forward mode, where ``sim`` (the
    rollouts) depends on ``z[sim_idx]`` only. Only those tangents run through the simulation;
    the others (:data:`OBSERVATION` parameters) go through ``post`` alone, so a camera frame,
    a clock offset and marker offsets add no simulation cost (a two-experiment lab fit of 16
    parameters pushes 2 tangents through the rollout instead of 16)."""
    p = z.shape[-1]
    sim_idx = np.asarray(sim_idx, int)
    obs_idx = np.setdiff1d(np.arange(p), sim_idx)
    eye = jnp.eye(p, dtype=z.dtype)
    s, lin = jax.linearize(lambda a: sim(z.at[sim_idx].set(a)), z[sim_idx])
    r, plin = jax.linearize(post, z, s)
    cols = []
    if len(sim_idx):
        ds = jax.vmap(lin)(jnp.eye(len(sim_idx), dtype=z.dtype))
        cols.append(jax.vmap(plin)(eye[sim_idx], ds))
    if len(obs_idx):
        zero = jax.tree_util.tree_map(jnp.zeros_like, s)
        cols.append(jax.vmap(lambda d: plin(d, zero))(eye[obs_idx]))
    order = np.argsort(np.concatenate([sim_idx, obs_idx]))
    return r, jnp.concatenate(cols)[order].T


def read_markers(model: Model, x):
    """Marker positions (M, 3) of node positions x (N, 3) (barycentric embedding)."""
    mn = jnp.asarray(model.marker_nodes)
    mw = jnp.asarray(model.marker_w)
    return jnp.einsum("mk,mkd->md", mw, x[mn])


def _at_times(model: Model, values: dict, mk, times):
    """Markers (T, M, 3) after each step, linearly interpolated to ``times + time_shift``
    (the reset state stands at t = 0)."""
    e = model.experiment
    grid = jnp.concatenate([read_markers(model, model.reset.x)[None], mk])
    s = jnp.asarray(times, mk.dtype) + jnp.asarray(values.get("time_shift", 0.0), mk.dtype)
    u = jnp.clip(s / e.dt, 0.0, e.n_rows)
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, e.n_rows - 1)
    f = (u - i)[:, None, None]
    return grid[i] * (1 - f) + grid[i + 1] * f


def rotation(w):
    """Rotation matrix (3, 3) of a rotation vector w (3,) (rad), smooth through w = 0."""
    k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], w.dtype)
    return jax.scipy.linalg.expm(k)


def rotation_np(w) -> np.ndarray:
    """Host twin of :func:`rotation` (Rodrigues' formula), for setting up and writing data."""
    w = np.asarray(w, float)
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _to_camera(values: dict, mk):
    if "frame_rotation" not in values and "frame_translation" not in values:
        return mk
    w = jnp.asarray(values.get("frame_rotation", np.zeros(3)), mk.dtype)
    p = jnp.asarray(values.get("frame_translation", np.zeros(3)), mk.dtype)
    return mk @ rotation(w).T + p


def initial_frame(model: Model, values: dict, rotation=None) -> tuple[np.ndarray, np.ndarray]:
    """A starting camera frame ``(rotation vector (3,), translation (3,))``: the rigid map
    (Kabsch, least squares over every valid sample) from the markers simulated at ``values``
    (robot frame, no clock offset) to the measured ones. A body that moves from the first step
    on is never at rest in the data, so the alignment is to the simulated motion, not to the
    rest shape. With a given ``rotation`` (or fewer than three markers: identity) only the
    translation is estimated."""
    e = model.experiment
    plain = {k: v for k, v in values.items() if k not in ("frame_rotation", "frame_translation",
                                                           "time_shift")}
    sim = np.asarray(compile_fn(lambda: simulate(model, plain))()[0], float)
    valid = np.ones(e.markers.shape[:2], bool) if e.marker_valid is None else e.marker_valid
    a, b = sim[valid], np.asarray(e.markers, float)[valid]
    if rotation is not None or e.markers.shape[1] < 3:
        w = np.zeros(3) if rotation is None else np.asarray(rotation, float)
        return w, b.mean(0) - rotation_np(w) @ a.mean(0)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    w = np.zeros(3) if angle < 1e-12 else axis / (2 * np.sin(angle)) * angle
    return w, cb - R @ ca


def simulate_with(model: Model, values: dict, commands, gravity):
    """Simulated markers (rows, M, 3) in the robot's frame and tensions (rows, C) of the
    model's experiment run with other ``commands`` (rows, C) and ``gravity`` (3,) (mm/s²):
    the experiment design evaluates candidate excitations with it (vmapped)."""
    e = model.experiment
    body = model.body
    params, off = physical_params(model, values)
    dtype = body.rest_x.dtype
    params = params.replace(gravity=jnp.asarray(gravity, dtype))
    cmd = jnp.asarray(commands, dtype) + off
    rows = cmd.shape[0]
    full = jnp.zeros((rows, body.n_cables), dtype).at[:, model.cable_idx].set(cmd)
    s0 = model.reset

    def read(x):
        return read_markers(model, x)

    if e.kind == "dynamic":
        _, traj = pipeline.rollout(body, params, s0, full)
        return jax.vmap(read)(traj.x), traj.tension[:, model.cable_idx]
    steps = e.ramp_steps + e.hold_steps
    ramp = jnp.minimum(jnp.arange(1, steps + 1, dtype=dtype) / e.ramp_steps, 1.0)
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (rows,) + a.shape), s0)
    fin, _ = pipeline.rollout(body, params, batch, ramp[:, None, None] * full[None],
                              batched=True, save_every=steps)
    return jax.vmap(read)(fin.x), fin.tension[:, model.cable_idx]


def residuals(model: Model, values: dict, marker_weight: float = 1.0,
              tension_weight: float = 1.0) -> jnp.ndarray:
    """Flat residual vector in units of the measurement noise (times the weights)."""
    mk, ten = simulate_raw(model, values)
    return residuals_of(model, values, mk, ten, marker_weight, tension_weight)


def residuals_of(model: Model, values: dict, mk, ten, marker_weight: float = 1.0,
                 tension_weight: float = 1.0) -> jnp.ndarray:
    """:func:`residuals` of a given simulation ``(mk, ten)`` of :func:`simulate_raw`."""
    e = model.experiment
    mk = observe(model, values, mk)
    d = mk - jnp.asarray(e.markers, mk.dtype)
    if e.marker_valid is not None:  # a missing sample contributes nothing
        d = d * jnp.asarray(e.marker_valid, mk.dtype)[..., None]
    r = [marker_weight * d.reshape(-1) / e.marker_noise]
    if e.tensions is not None and tension_weight > 0:
        r.append(tension_weight * (ten - e.tensions).reshape(-1) / e.tension_noise)
    return jnp.concatenate(r)


def n_residuals(model: Model, tension_weight: float = 1.0) -> int:
    """Residuals that carry data (missing marker samples excluded)."""
    e = model.experiment
    n = 3 * e.n_valid
    if e.tensions is not None and tension_weight > 0:
        n += int(np.size(e.tensions))
    return n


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
             with_tensions: bool = True, cg_iters: int = 32, markers=None,
             initial_velocity=None, material: str = "corotational",
             friction_model: str = "projected", add_noise: bool = True,
             dtype=None) -> Experiment:
    """Simulate an experiment with known parameters ``truth`` and add Gaussian noise.

    The generating simulator uses ``cg_iters`` (default 32, twice the fit's) so the fit does not
    see its own discretisation of the solver; ``material`` and ``mesh`` may differ from the
    fit's to measure model mismatch. ``noise`` is the stated marker noise; ``add_noise=False``
    returns the exact simulation (for resampling into lab files). ``friction_model``: the
    tripod floor's (:attr:`Experiment.friction_model`). Returns the
    :class:`Experiment` (noisy data, the truth kept in ``truth``).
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
                             tension_noise=tension_noise, friction_model=friction_model,
                             initial_velocity=None if initial_velocity is None
                             else tuple(float(v) for v in initial_velocity))
    model = build_model(placeholder, cg_iters=cg_iters, material=material, dtype=dtype)
    vals = nominal_values(model)
    vals.update(truth)
    mk, ten = compile_fn(lambda: simulate(model, vals))()
    mk, ten = np.asarray(mk, float), np.asarray(ten, float)
    if not (np.all(np.isfinite(mk)) and np.all(np.isfinite(ten))):
        raise pipeline.SimulationError("the synthetic experiment diverged")
    if add_noise:
        rng = np.random.default_rng(seed + 1)
        mk = mk + rng.normal(0.0, noise, mk.shape)
        ten = ten + rng.normal(0.0, tension_noise, ten.shape)
    return dataclasses.replace(placeholder, markers=mk,
                               tensions=ten if with_tensions else None,
                               truth=to_host({k: vals[k] for k in vals}))
