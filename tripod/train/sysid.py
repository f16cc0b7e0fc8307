"""Differentiable system identification: fit physical parameters of a scene to measured data.

An :class:`Experiment` is what a bench produces: cable commands over time and measured marker
positions (points of the body, e.g. a tracked leg tip or platform points), optionally measured
cable tensions (load cells or motor current). Two kinds:

* ``static`` (quasi-static): every row is an independent equilibrium. From the scene's reset
  state the command is ramped in over ``ramp_steps`` and held for ``hold_steps``; markers and
  tensions are read at the end.
* ``dynamic``: rows are consecutive time steps (``dt``) from the reset state; markers and
  tensions are read after every step.

The fit minimises ``½ mean(r²)`` of the residuals ``r`` in units of the stated measurement
noise (markers ``marker_noise`` mm, tensions ``tension_noise`` mN, each times a user weight),
differentiating through the whole simulation (``lax.scan`` with per-step rematerialisation).
Parameters live in a bounded transform space (log-space for positive quantities), several random
starts run together under ``vmap``, optimised by Levenberg–Marquardt on the residuals (default;
forward-mode Jacobians: a handful of parameters converge in ~5 iterations) or by optax's L-BFGS
or Adam on the loss (reverse mode), stopping early on convergence. The uncertainty is the
Gauss–Newton covariance ``s² (JᵀJ)⁻¹`` with
``s² = Σr² / (n − p)`` at the best start (``J`` by forward-mode autodiff in physical units).

What is identifiable (measured with :func:`sensitivities`, leg scene): with displacement
commands (SOFA's cable mode) the leg's shape is nearly independent of E — the cable length fixes
the curvature — so E shows in the tensions (∝ E) and in the dynamics; ν shows in the shape
(≈ 1.4 mm of tip motion per unit ν). The data generator therefore records tensions by default.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tripod.fem import pipeline
from tripod.fem.cables import embed_points
from tripod.fem.types import Params, SimConfig

KINDS = ("static", "dynamic")
SCENES = ("leg", "tripod")
CABLE_MODES = {"displacement": "two_sided", "force": "force"}

#: Fittable parameters: (transform, default lower bound, default upper bound).
#: ``log``: bounded in log space (positive quantities); ``lin``: bounded linearly.
PARAM_SPACE = {
    "E": ("log", 100.0, 1.0e6),
    "nu": ("lin", -0.9, 0.49),
    "mass": ("log", 1.0e-3, 100.0),
    "alpha": ("lin", 0.0, 100.0),
    "beta": ("lin", 0.0, 0.05),
    "friction": ("log", 1.0e-3, 50.0),
    "offsets": ("lin", -10.0, 10.0),
}

DATA_VERSION = 1
OPTIMIZERS = ("lm", "lbfgs", "adam")


class DataError(ValueError):
    """A measured-data file or array is malformed (names the problem)."""


# --------------------------------------------------------------------------------------------
# data


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Measured data of one bench experiment (host arrays).

    Attributes:
      scene: ``"leg"`` or ``"tripod"``; mesh: mesh name or path of that scene.
      kind: ``"static"`` or ``"dynamic"`` (see the module docstring).
      cable_names: (C,) names of the commanded cables, in column order.
      commands: (T, C) cable shortenings (mm) in ``displacement`` mode, tensions (mN) in
        ``force`` mode.
      markers: (T, M, 3) measured marker positions (mm).
      marker_rest: (M, 3) marker positions in the undeformed mesh (mm); each is embedded in
        the element that contains it (barycentric), so any body point can be a marker.
      tensions: (T, C) measured cable tensions (mN) or None.
      dt: time step (s). ramp_steps, hold_steps: per-row schedule of static experiments.
      cable_mode: ``"displacement"`` (SOFA's exact length) or ``"force"``.
      gravity: (3,) gravity of the experiment (mm/s²), e.g. tilted for a tilt-table slide.
      marker_noise: measurement noise of the markers (mm); tension_noise: of tensions (mN;
        default 2 N — the leg's tensions reach ~600 N at 20 mm shortening).
      truth: parameters the data was generated with (synthetic data only; never used by the
        fit, kept for reports).
      touchdown_slip_speed: the tripod floor's ``Floor.touchdown_slip_speed`` (mm/s) for this
        experiment; it only affects the ``"lagged"`` friction model. (With that model and
        None, feet nodes that lift and land again re-stick, and a tripod on a 25° tilt at
        μ = 0.1 slid 8 mm in 1 s instead of 1,600; with 20 mm/s it slid at
        g (sin θ − μ cos θ) to 0.1 %. The default projected model needs no such setting.)
      initial_velocity: (3,) velocity (mm/s) given to every node at the start (a push), with
        the contact state cleared so the feet start sliding; None: start from rest. A slide
        that starts from rest breaks loose at a step that jumps with μ (the loss is then
        rough, 0.5 → 27 between μ = 0.30 and 0.31); a pushed robot slides from the first
        step and the loss is smooth in μ.
    """

    scene: str
    mesh: str
    kind: str
    cable_names: tuple
    commands: np.ndarray
    markers: np.ndarray
    marker_rest: np.ndarray
    tensions: np.ndarray | None = None
    dt: float = 0.01
    ramp_steps: int = 5
    hold_steps: int = 20
    cable_mode: str = "displacement"
    gravity: tuple = (0.0, 0.0, -9810.0)
    marker_noise: float = 0.5
    tension_noise: float = 2000.0
    truth: dict | None = None
    touchdown_slip_speed: float | None = 20.0
    initial_velocity: tuple | None = None

    def __post_init__(self):
        validate_experiment(self)

    @property
    def n_rows(self) -> int:
        return int(self.commands.shape[0])

    def meta(self) -> dict:
        keys = ("scene", "mesh", "kind", "dt", "ramp_steps", "hold_steps", "cable_mode",
                "marker_noise", "tension_noise", "touchdown_slip_speed")
        out = {k: getattr(self, k) for k in keys}
        out.update(version=DATA_VERSION, cable_names=list(self.cable_names),
                   initial_velocity=None if self.initial_velocity is None
                   else list(self.initial_velocity),
                   gravity=list(self.gravity), marker_rest=self.marker_rest.tolist(),
                   truth=self.truth)
        return out


def validate_experiment(e: Experiment) -> None:
    """Raise :class:`DataError` naming the first problem of an experiment."""
    if e.scene not in SCENES:
        raise DataError(f"scene must be one of {SCENES}, got {e.scene!r}")
    if e.kind not in KINDS:
        raise DataError(f"kind must be one of {KINDS}, got {e.kind!r}")
    if e.cable_mode not in CABLE_MODES:
        raise DataError(f"cable_mode must be one of {tuple(CABLE_MODES)}, got {e.cable_mode!r}")
    c = np.asarray(e.commands)
    m = np.asarray(e.markers)
    r = np.asarray(e.marker_rest)
    if c.ndim != 2 or c.shape[1] != len(e.cable_names):
        raise DataError(f"commands must be (T, {len(e.cable_names)}) for cables "
                        f"{list(e.cable_names)}, got {c.shape}")
    if c.shape[0] == 0:
        raise DataError("the data has no rows")
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] == 0:
        raise DataError(f"marker_rest must be (M, 3) with M ≥ 1, got {r.shape}")
    if m.shape != (c.shape[0], r.shape[0], 3):
        raise DataError(f"markers must be (T, M, 3) = ({c.shape[0]}, {r.shape[0]}, 3) to match "
                        f"{c.shape[0]} command rows and {r.shape[0]} markers, got {m.shape}")
    if e.tensions is not None and np.asarray(e.tensions).shape != c.shape:
        raise DataError(f"tensions must have the commands' shape {c.shape}, got "
                        f"{np.asarray(e.tensions).shape}")
    for name, a in (("commands", c), ("markers", m), ("marker_rest", r),
                    ("tensions", e.tensions)):
        if a is not None and not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(np.asarray(a)))[0]
            raise DataError(f"{name} contains NaN or inf (first at index {tuple(bad)})")
    if not (e.dt > 0):
        raise DataError(f"dt must be positive, got {e.dt}")
    if e.kind == "static" and (e.ramp_steps < 1 or e.hold_steps < 0):
        raise DataError(f"static experiments need ramp_steps ≥ 1 and hold_steps ≥ 0, got "
                        f"{e.ramp_steps}, {e.hold_steps}")
    if not (e.marker_noise > 0 and e.tension_noise > 0):
        raise DataError("marker_noise and tension_noise must be positive")
    if len(e.gravity) != 3:
        raise DataError(f"gravity must have 3 components, got {e.gravity}")
    if e.initial_velocity is not None and len(e.initial_velocity) != 3:
        raise DataError(f"initial_velocity must have 3 components, got {e.initial_velocity}")


def save_experiment(e: Experiment, path: str | Path) -> Path:
    """Write an experiment as ``.npz`` (arrays + ``meta`` JSON) or ``.csv`` (+ ``.json``).

    CSV layout: one row per time step / equilibrium, columns ``u_<cable>`` (commands),
    ``m<k>_x, m<k>_y, m<k>_z`` (markers), optionally ``T_<cable>`` (tensions); everything else
    (scene, kind, dt, marker rest positions, …) in the sidecar ``<file>.json``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        arrays = dict(commands=e.commands, markers=e.markers, marker_rest=e.marker_rest,
                      meta=np.array(json.dumps(e.meta())))
        if e.tensions is not None:
            arrays["tensions"] = e.tensions
        np.savez(path, **arrays)
    elif path.suffix == ".csv":
        cols, data = _csv_columns(e)
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerows(np.round(data, 6).tolist())
        meta = e.meta()
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    else:
        raise DataError(f"data files are .npz or .csv, got {path.name!r}")
    return path


def _csv_columns(e: Experiment):
    cols = [f"u_{c}" for c in e.cable_names]
    blocks = [e.commands]
    for k in range(e.marker_rest.shape[0]):
        cols += [f"m{k}_{a}" for a in "xyz"]
    blocks.append(e.markers.reshape(e.n_rows, -1))
    if e.tensions is not None:
        cols += [f"T_{c}" for c in e.cable_names]
        blocks.append(e.tensions)
    return cols, np.concatenate(blocks, axis=1)


def load_experiment(path: str | Path) -> Experiment:
    """Read an experiment written by :func:`save_experiment` (or by hand in that format)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"data file not found: {path}")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "meta" not in z:
                    raise DataError(f"{path.name}: missing the 'meta' entry (JSON metadata)")
                meta = json.loads(str(z["meta"]))
                for k in ("commands", "markers"):
                    if k not in z:
                        raise DataError(f"{path.name}: missing array {k!r}")
                commands, markers = z["commands"], z["markers"]
                tensions = z["tensions"] if "tensions" in z else None
                if "marker_rest" in z:
                    meta["marker_rest"] = z["marker_rest"].tolist()
        elif path.suffix == ".csv":
            side = path.with_suffix(".json")
            if not side.exists():
                raise DataError(f"{path.name}: missing its metadata file {side.name}")
            meta = json.loads(side.read_text())
            commands, markers, tensions = _read_csv(path, meta)
        else:
            raise DataError(f"data files are .npz or .csv, got {path.name!r}")
    except (OSError, ValueError, json.JSONDecodeError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"cannot read {path}: {err}") from err
    for k in ("scene", "kind", "cable_names", "marker_rest"):
        if k not in meta:
            raise DataError(f"{path.name}: metadata lacks {k!r}")
    kw = {k: meta[k] for k in ("dt", "ramp_steps", "hold_steps", "cable_mode", "marker_noise",
                                "tension_noise", "truth", "touchdown_slip_speed") if k in meta}
    for k in ("gravity", "initial_velocity"):
        if meta.get(k) is not None:
            kw[k] = tuple(float(g) for g in meta[k])
    return Experiment(scene=meta["scene"], mesh=meta.get("mesh", f"{meta['scene']}_coarse"),
                      kind=meta["kind"], cable_names=tuple(meta["cable_names"]),
                      commands=np.asarray(commands, float), markers=np.asarray(markers, float),
                      marker_rest=np.asarray(meta["marker_rest"], float),
                      tensions=None if tensions is None else np.asarray(tensions, float), **kw)


def _read_csv(path: Path, meta: dict):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise DataError(f"{path.name} is empty")
    header, body = rows[0], rows[1:]
    names = meta.get("cable_names", [])
    n_markers = len(meta.get("marker_rest", []))
    need = [f"u_{c}" for c in names] + [f"m{k}_{a}" for k in range(n_markers) for a in "xyz"]
    missing = [c for c in need if c not in header]
    if missing:
        raise DataError(f"{path.name}: missing columns {missing}")
    widths = {len(r) for r in body}
    if widths - {len(header)}:
        raise DataError(f"{path.name}: rows have {sorted(widths)} fields, the header "
                        f"{len(header)}")
    try:
        data = np.array([[float(v) for v in r] for r in body]).reshape(len(body), len(header))
    except ValueError as err:
        raise DataError(f"{path.name}: non-numeric value ({err})") from None
    col = {c: i for i, c in enumerate(header)}
    commands = data[:, [col[f"u_{c}"] for c in names]]
    markers = data[:, [col[f"m{k}_{a}"] for k in range(n_markers) for a in "xyz"]]
    markers = markers.reshape(len(body), n_markers, 3)
    tcols = [f"T_{c}" for c in names]
    tensions = None
    if any(c in col for c in tcols):
        if not all(c in col for c in tcols):
            raise DataError(f"{path.name}: tension columns must cover every cable {tcols}")
        tensions = data[:, [col[c] for c in tcols]]
    return commands, markers, tensions


# --------------------------------------------------------------------------------------------
# simulating an experiment


def default_markers(scene: str) -> np.ndarray:
    """Marker rest positions (M, 3) the generator uses.

    Leg (21): the tip centre, 8 tip-rim points 20 mm off the axis, and rings of 6 surface
    points at 90 mm and 132 mm down (the rings see ν through the section's shape change; 7
    markers gave σ_ν 0.012 on the static experiment, these 21 give 0.0095). Tripod (4): the
    platform top centre and three top points 60 mm out.
    """
    def ring(n, r, z, off=0.0):
        a = np.deg2rad(np.arange(n) * 360.0 / n + off)
        return np.stack([r * np.cos(a), r * np.sin(a), np.full(n, z)], 1)

    if scene == "leg":
        return np.concatenate([[[0.0, 0.0, -175.0]], ring(8, 20.0, -175.0),
                               ring(6, 24.5, -90.0, 30.0), ring(6, 24.5, -132.0)])
    return np.concatenate([[[0.0, 0.0, 44.0]], ring(3, 60.0, 44.0)])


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
    from tripod import scenes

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
    kw = {k: jnp.asarray(values[k], dtype) for k in ("E", "nu", "mass", "alpha", "beta",
                                                     "friction") if k in values}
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


# --------------------------------------------------------------------------------------------
# the fit


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """What to fit and how.

    Attributes:
      fit: names of fitted parameters (keys of :data:`PARAM_SPACE`).
      init: initial values (physical units); missing ones start at the scene's nominal value.
      bounds: name → (lo, hi) overriding :data:`PARAM_SPACE` defaults.
      fixed: parameters held at given values (not fitted), e.g. a known mass.
      starts: random starts run together (vmap); the first is ``init`` itself, the others are
        drawn log-uniformly within ``spread``× of it (linearly ±``spread_lin`` for ν, offsets).
      optimizer: ``"lm"`` (Levenberg–Marquardt on the residuals, default: a few iterations
        for a handful of parameters), optax ``"lbfgs"`` or optax ``"adam"``; learning_rate:
        Adam's (in transform space).
      max_iters, check_every: iteration budget and how often convergence is checked (jitted
        chunks of ``check_every`` iterations).
      rtol: stop when the best start's loss changed by less than ``rtol`` (relative) over a
        chunk (waiting for every start stalled on slow starts: 44 iterations instead of 8).
      marker_weight, tension_weight: weights of the two residual groups.
      cg_iters: CG iterations of the fitting simulator.
      seed: seed of the random starts.
    """

    fit: tuple = ("E", "nu")
    init: dict = dataclasses.field(default_factory=dict)
    bounds: dict = dataclasses.field(default_factory=dict)
    fixed: dict = dataclasses.field(default_factory=dict)
    starts: int = 4
    spread: float = 3.0
    spread_lin: float = 0.15
    optimizer: str = "lm"
    learning_rate: float = 0.05
    max_iters: int = 200
    check_every: int = 4
    rtol: float = 1e-4
    marker_weight: float = 1.0
    tension_weight: float = 1.0
    cg_iters: int = 8
    seed: int = 0

    def __post_init__(self):
        unknown = [k for k in (*self.fit, *self.init, *self.bounds, *self.fixed)
                   if k not in PARAM_SPACE]
        if unknown:
            raise ValueError(f"unknown parameters {unknown}; fittable: {list(PARAM_SPACE)}")
        if not self.fit:
            raise ValueError("nothing to fit: FitConfig.fit is empty")
        both = set(self.fit) & set(self.fixed)
        if both:
            raise ValueError(f"parameters {sorted(both)} are both fitted and fixed")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        for k, (lo, hi) in self.bounds.items():
            if not lo < hi:
                raise ValueError(f"bounds of {k}: lower {lo} must be below upper {hi}")
            if PARAM_SPACE[k][0] == "log" and lo <= 0:
                raise ValueError(f"bounds of {k} must be positive (log-space parameter)")
        for k in ("starts", "max_iters", "check_every", "cg_iters"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"FitConfig.{k} must be >= 1, got {getattr(self, k)}")
        if not self.spread >= 1:
            raise ValueError(f"FitConfig.spread must be >= 1, got {self.spread}")

    def bound(self, name: str):
        kind, lo, hi = PARAM_SPACE[name]
        lo, hi = self.bounds.get(name, (lo, hi))
        return kind, float(lo), float(hi)


class _Transform:
    """Bounded transform between physical values and an unconstrained flat vector z."""

    def __init__(self, cfg: FitConfig, n_cables: int):
        self.names = list(cfg.fit)
        self.sizes = [n_cables if k == "offsets" else 1 for k in self.names]
        self.spec = [cfg.bound(k) for k in self.names]

    def _split(self, z):
        out, i = [], 0
        for s in self.sizes:
            out.append(z[..., i:i + s])
            i += s
        return out

    def to_values(self, z) -> dict:
        vals = {}
        for k, (kind, lo, hi), zz in zip(self.names, self.spec, self._split(z), strict=True):
            f = jax.nn.sigmoid(zz)
            v = jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * f) if kind == "log" \
                else lo + (hi - lo) * f
            vals[k] = v if k == "offsets" else v[..., 0]
        return vals

    def to_z(self, values: dict) -> np.ndarray:
        zs = []
        for k, s, (kind, lo, hi) in zip(self.names, self.sizes, self.spec, strict=False):
            v = np.broadcast_to(np.asarray(values[k], float), (s,))
            if np.any(v <= lo) or np.any(v >= hi):
                raise ValueError(f"initial {k} = {v.tolist()} violates its bounds ({lo}, {hi})")
            f = (np.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if kind == "log" \
                else (v - lo) / (hi - lo)
            zs.append(np.log(f) - np.log1p(-f))
        return np.concatenate(zs)


def nominal_values(model: Model) -> dict:
    p = model.scene.params
    out = {k: float(getattr(p, k)) for k in ("E", "nu", "mass", "alpha", "beta", "friction")}
    out["offsets"] = np.zeros(len(model.cable_idx))
    return out


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit`: best values, their 1σ uncertainty, the loss history per start."""

    values: dict
    sigma: dict
    loss: float
    history: np.ndarray  # (iters, starts)
    start_values: list
    start_losses: np.ndarray
    iterations: int
    converged: bool
    seconds: float
    compile_seconds: float
    n_residuals: int
    reduced_chi2: float

    def summary(self) -> dict:
        def clean(d):
            return {k: (np.asarray(v).tolist()) for k, v in d.items()}
        return dict(values=clean(self.values), sigma=clean(self.sigma), loss=self.loss,
                    iterations=self.iterations, converged=self.converged,
                    seconds=round(self.seconds, 2), compile_seconds=round(self.compile_seconds, 2),
                    n_residuals=self.n_residuals, reduced_chi2=self.reduced_chi2,
                    start_values=[clean(v) for v in self.start_values],
                    start_losses=np.asarray(self.start_losses).tolist())


def fit(model: Model, cfg: FitConfig, progress: bool = True) -> FitResult:
    """Fit ``cfg.fit`` to the model's experiment (see the module docstring)."""
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    tr = _Transform(cfg, len(model.cable_idx))
    base = nominal_values(model)
    base.update({k: v for k, v in cfg.fixed.items()})
    init = dict(base)
    init.update(cfg.init)
    z0 = tr.to_z(init)
    rng = np.random.default_rng(cfg.seed)
    starts = [init]
    for _ in range(cfg.starts - 1):
        v = dict(init)
        for k in cfg.fit:
            kind, lo, hi = cfg.bound(k)
            x = np.asarray(init[k], float)
            if kind == "log":
                x = x * np.exp(rng.uniform(-1, 1, x.shape) * math.log(cfg.spread))
            else:
                x = x + rng.uniform(-1, 1, x.shape) * cfg.spread_lin
            eps = 1e-6 * (hi - lo)
            v[k] = np.clip(x, lo + eps, hi - eps)
        starts.append(v)
    z_init = jnp.asarray(np.stack([tr.to_z(v) for v in starts]), model.body.rest_x.dtype)
    del z0
    fixed = {k: v for k, v in base.items() if k not in cfg.fit}

    def loss_fn(z):
        vals = dict(fixed)
        vals.update(tr.to_values(z))
        r = residuals(model, vals, cfg.marker_weight, cfg.tension_weight)
        return 0.5 * jnp.mean(r ** 2)

    def res_fn(z):
        vals = dict(fixed)
        vals.update(tr.to_values(z))
        return residuals(model, vals, cfg.marker_weight, cfg.tension_weight)

    if cfg.optimizer == "lbfgs":
        opt = optax.lbfgs()
    elif cfg.optimizer == "adam":
        opt = optax.adam(cfg.learning_rate)
    else:
        opt = _levenberg_marquardt(res_fn)
    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    def one_iter(carry, _):
        z, state = carry
        if cfg.optimizer == "lbfgs":
            value, grad = value_and_grad(z, state=state)
            upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss_fn)
        elif cfg.optimizer == "adam":
            value, grad = jax.value_and_grad(loss_fn)(z)
            upd, state = opt.update(grad, state, z)
        else:
            upd, state, value = opt.update(z, state)
        z = optax.apply_updates(z, upd)
        return (z, state), value

    def chunk(z, state):
        (z, state), vals = jax.lax.scan(one_iter, (z, state), None, length=cfg.check_every)
        return z, state, vals

    chunk_b = jax.jit(jax.vmap(chunk, out_axes=(0, 0, 1)))
    state = jax.vmap(opt.init)(z_init)
    z = z_init
    hist = []
    t0 = time.perf_counter()
    compile_s = 0.0
    converged = False
    n_chunks = -(-cfg.max_iters // cfg.check_every)
    bar = tqdm(range(n_chunks), desc="sysid fit", disable=not progress, leave=False)
    for i in bar:
        z, state, vals = chunk_b(z, state)
        vals = np.asarray(vals)
        if i == 0:
            compile_s = time.perf_counter() - t0
        hist.append(vals)
        bar.set_postfix(loss=f"{np.nanmin(vals[-1]):.4g}")
        if not np.all(np.isfinite(vals[-1])) and not np.any(np.isfinite(vals[-1])):
            raise pipeline.SimulationError("every start's loss is non-finite")
        best_now = np.nanmin(np.where(np.isfinite(vals[-1]), vals[-1], np.nan))
        best_before = np.nanmin(np.where(np.isfinite(vals[0]), vals[0], np.nan))
        if i > 0 and abs(best_before - best_now) < cfg.rtol * abs(best_now):
            converged = True
            break
    bar.close()
    history = np.concatenate(hist, axis=0)
    final = np.asarray(jax.jit(jax.vmap(loss_fn))(z))
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    start_values = [_to_host({**fixed, **tr.to_values(z[j])}) for j in range(len(final))]
    values = start_values[best]
    sigma, chi2, n = _gauss_newton_sigma(model, values, cfg)
    return FitResult(values=values, sigma=sigma, loss=float(final[best]), history=history,
                     start_values=start_values, start_losses=final,
                     iterations=len(history), converged=converged,
                     seconds=time.perf_counter() - t_start, compile_seconds=compile_s,
                     n_residuals=n, reduced_chi2=chi2)


class _LMState(NamedTuple):
    damping: jnp.ndarray  # () Marquardt λ


class _levenberg_marquardt:
    """Levenberg–Marquardt on the residual vector (Jacobian by forward mode, p tangents).

    For the handful of parameters of a system identification the Gauss–Newton model of the
    least-squares loss converges in a few iterations where first-order methods need tens; each
    iteration costs one forward-mode Jacobian and one trial evaluation. A rejected trial
    (loss not decreased) leaves z and raises λ ×4; an accepted one lowers it ×1/3.
    """

    def __init__(self, res_fn, damping0: float = 1e-3):
        self.res_fn = res_fn
        self.damping0 = damping0

    def init(self, z):
        return _LMState(damping=jnp.asarray(self.damping0, z.dtype))

    def update(self, z, state):
        r, jvp_fn = jax.linearize(self.res_fn, z)
        J = jax.vmap(jvp_fn, out_axes=1)(jnp.eye(z.shape[0], dtype=z.dtype))  # (n, p)
        g = J.T @ r
        H = J.T @ J
        d = jnp.diag(H)
        step = -jnp.linalg.solve(H + state.damping * jnp.diag(d + 1e-12 * jnp.max(d)), g)
        value = 0.5 * jnp.mean(r ** 2)
        r_new = self.res_fn(z + step)
        new = 0.5 * jnp.mean(r_new ** 2)
        ok = jnp.isfinite(new) & (new < value)
        step = jnp.where(ok, step, 0.0)
        lam = jnp.clip(jnp.where(ok, state.damping / 3.0, state.damping * 4.0), 1e-9, 1e9)
        return step, _LMState(damping=lam), value


def _to_host(d: dict) -> dict:
    return {k: (np.asarray(v).tolist() if np.ndim(v) else float(v)) for k, v in d.items()}


def _gauss_newton_sigma(model: Model, values: dict, cfg: FitConfig):
    """1σ of the fitted parameters from ``s² (JᵀJ)⁻¹`` (J in physical units, forward mode)."""
    names = list(cfg.fit)
    flat = {k: jnp.atleast_1d(jnp.asarray(values[k], model.body.rest_x.dtype)) for k in names}
    sizes = [int(flat[k].shape[0]) for k in names]
    p0 = jnp.concatenate([flat[k] for k in names])

    def res(p):
        vals = dict(values)
        i = 0
        for k, s in zip(names, sizes, strict=False):
            vals[k] = p[i:i + s] if k == "offsets" else p[i]
            i += s
        return residuals(model, vals, cfg.marker_weight, cfg.tension_weight)

    r = np.asarray(jax.jit(res)(p0), float)
    J = np.asarray(jax.jit(jax.jacfwd(res))(p0), float)
    n, k = J.shape
    chi2 = float(r @ r / max(n - k, 1))
    cov = chi2 * np.linalg.pinv(J.T @ J)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    out, i = {}, 0
    for name, s in zip(names, sizes, strict=False):
        out[name] = sd[i:i + s].tolist() if name == "offsets" else float(sd[i])
        i += s
    return out, chi2, n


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
                               truth=_to_host({k: vals[k] for k in vals}))


# --------------------------------------------------------------------------------------------
# outputs


def params_config(values: dict) -> dict:
    """The fitted physical parameters as a config the scenes, env and trainer load
    (:func:`load_params`)."""
    keys = ("E", "nu", "mass", "alpha", "beta", "friction")
    return {"params": {k: float(values[k]) for k in keys if k in values},
            "cable_offsets": np.asarray(values.get("offsets", [])).tolist()}


def load_params(path: str | Path, base: Params | None = None) -> Params:
    """Read a ``params.json`` written by the fit into :class:`Params` (over ``base``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"parameter file not found: {path}")
    try:
        d = json.loads(path.read_text())["params"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is not a parameter file (needs a 'params' object): {err}"
                         ) from None
    unknown = [k for k in d if k not in ("E", "nu", "mass", "alpha", "beta", "friction")]
    if unknown:
        raise ValueError(f"{path}: unknown parameters {unknown}")
    base = base or Params.create()
    Params.create(**d)  # validates values
    return base.replace(**{k: jnp.asarray(v, base.E.dtype) for k, v in d.items()})
