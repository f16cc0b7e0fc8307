"""Experiment design: choose the excitation that best identifies the fitted parameters from
marker tracks, and predict each parameter's 1σ before any data is taken.

For a least-squares fit with marker noise σ the information an experiment carries about the
parameters θ is the Fisher matrix ``F = JᵀJ`` of the residuals ``r = (simulated − measured)/σ``
(``J = ∂r/∂θ`` by forward-mode autodiff through the whole simulation); the expected covariance
of the fit is ``F⁻¹`` (the Cramér–Rao bound, which the Gauss–Newton fit reaches for small
noise). Nuisance parameters (a camera frame, a clock offset, cable offsets) are fitted along,
so they are part of θ and their uncertainty widens the others' (the marginal of ``F⁻¹``).

Candidates are dynamic experiments of the given duration: piecewise-constant random cable
levels, held for a segment of 2–50 steps (short segments ring the body's modes, long ones reach
equilibria), at a few amplitudes, in every cable mode the rig has (``displacement``: SOFA's
exact length; ``force``: a commanded tension) and every gravity orientation it offers (a tilt
table turns gravity about the y axis toward +x). All candidates of one cable mode are evaluated
in one vmapped, compiled Jacobian. The design maximises ``log det`` of the marginal Fisher
matrix of the fitted parameters in relative units (ln E, ln mass, ln μ; ν, α, β as they are),
i.e. it minimises the volume of the expected confidence ellipsoid (D-optimality).

The design is local: F is evaluated at a guess of the parameters (the scene's nominal values by
default). A guess 3× off still ranks excitations sensibly because the ranking, not the value,
is what is used; the fit itself reports the σ at its result.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem.types import PARAM_NAMES, Params
from tripod.sysid.data import CABLE_MODES, DataError, Experiment, default_markers
from tripod.sysid.model import (
    NUISANCE,
    PARAM_SPACE,
    build_model,
    compile_fn,
    jacobian,
    nominal_values,
    observe,
    simulate_with,
    simulation_index,
    synthetic_commands,
)

#: Segment lengths (steps) and amplitude fractions of the candidate excitations. Short
#: segments carry the most about E: with displacement commands the leg follows the cable
#: shape, and E shows in how it lags and rings (at 43 MPa, 2 s at full scale: σ_E 1.0 % with
#: 2-step segments against 2.3 % with 5-step ones).
SEGMENTS = (2, 3, 5, 10, 25, 50)
AMPLITUDES = (0.5, 1.0)
#: Full-scale command of each cable mode: shortening (mm; the study's range 0..25) and tension
#: (mN; 100 N bends the nominal coarse leg's tip by ≈ 7 mm).
FULL_SCALE = {"displacement": 25.0, "force": 1.0e5}


@dataclasses.dataclass(frozen=True)
class Design:
    """A designed experiment and its expected uncertainty.

    Attributes:
      scene, mesh: the scene it was designed on.
      fit: the parameters the fit will estimate; nuisance: nuisance parameters fitted along.
      guess: parameter values F was evaluated at.
      cable_mode, gravity (3,) mm/s², tilt_deg, commands (T, C): the chosen experiment
        (cable_names in column order); dt: its step (s).
      marker_rest (M, 3) mm, marker_noise mm: the markers the design assumed.
      sigma: expected 1σ of each fitted parameter at the guess (physical units).
      candidates: one row per candidate (mode, tilt, segment, amplitude, seed, log det,
        expected σ of each fitted parameter), best first.
    """

    scene: str
    mesh: str
    fit: tuple
    nuisance: tuple
    guess: dict
    cable_mode: str
    gravity: tuple
    tilt_deg: float
    cable_names: tuple
    commands: np.ndarray
    dt: float
    marker_rest: np.ndarray
    marker_noise: float
    sigma: dict
    candidates: list

    @property
    def seconds(self) -> float:
        return float(self.commands.shape[0] * self.dt)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["commands"] = np.asarray(self.commands).tolist()
        d["marker_rest"] = np.asarray(self.marker_rest).tolist()
        return d

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=1))
        return path


def load_design(path: str | Path) -> Design:
    """Read a design written by :meth:`Design.save`."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"design file not found: {path}")
    try:
        d = json.loads(path.read_text())
        d = {f.name: d[f.name] for f in dataclasses.fields(Design)}
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise DataError(f"{path.name} is not a design file ({err!r})") from None
    d.update(fit=tuple(d["fit"]), nuisance=tuple(d["nuisance"]), gravity=tuple(d["gravity"]),
             cable_names=tuple(d["cable_names"]), commands=np.asarray(d["commands"], float),
             marker_rest=np.asarray(d["marker_rest"], float))
    return Design(**d)


def tilt_gravity(tilt_deg: float, g: float = 9810.0) -> tuple:
    """Gravity (mm/s²) of a tilt table turned by ``tilt_deg`` about y (toward +x)."""
    th = np.deg2rad(tilt_deg)
    return (float(g * np.sin(th)), 0.0, float(-g * np.cos(th)))


def candidate_commands(scene: str, mode: str, steps: int, segment: int, amplitude: float,
                       seed: int) -> tuple[tuple, np.ndarray]:
    """``(cable_names, (steps, C))`` piecewise-constant random levels in ``[0, amplitude]``
    held for ``segment`` steps; each cable is active in a segment with probability 0.6."""
    names, _ = synthetic_commands(scene, "dynamic", 1, 0, mode)
    rng = np.random.default_rng(seed)
    n_seg = -(-steps // segment)
    levels = rng.uniform(0.0, amplitude, (n_seg, len(names)))
    levels *= rng.random((n_seg, len(names))) < 0.6
    return names, np.repeat(levels, segment, axis=0)[:steps]


def _directions(model, names):
    """Tangent layout: (name, shape) per parameter in the order of F's rows."""
    return [(k, model.shape(k)) for k in names]


def _perturbed(values: dict, layout, a):
    v = dict(values)
    i = 0
    for k, shape in layout:
        size = int(np.prod(shape))
        d = a[i:i + size].reshape(shape)
        i += size
        base = v.get(k, np.zeros(shape))
        v[k] = base * jnp.exp(d) if PARAM_SPACE[k][0] == "log" else base + d
    return v


def fisher(model, values: dict, names, commands, gravity, times=None, noise: float = 0.5):
    """Fisher matrix (P, P) of the marker residuals with respect to ``names`` (relative units
    for log-space parameters, see the module docstring) for one candidate excitation.

    ``model`` is a dynamic model whose experiment has ``len(commands)`` rows (the reset state,
    scene and markers are taken from it); traceable in ``commands`` and ``gravity``. Only the
    parameters that change the simulation are differentiated through it
    (:func:`~tripod.sysid.model.jacobian`).
    """
    layout = _directions(model, names)
    size = sum(int(np.prod(shape)) for _, shape in layout)

    def sim(a):
        return simulate_with(model, _perturbed(values, layout, a), commands, gravity)[0]

    def post(a, mk):
        return observe(model, _perturbed(values, layout, a), mk, times).reshape(-1) / noise

    _, J = jacobian(sim, post, jnp.zeros(size, model.body.rest_x.dtype),
                    simulation_index(layout))
    return J.T @ J


def marginal(F, layout, fit) -> np.ndarray:
    """Covariance (in F's units) of the fitted parameters with the nuisance marginalised."""
    cov = np.linalg.pinv(np.asarray(F, float))
    idx, i = [], 0
    for k, shape in layout:
        size = int(np.prod(shape))
        if k in fit:
            idx += list(range(i, i + size))
        i += size
    return cov[np.ix_(idx, idx)]


def design(scene: str = "leg", fit=("E", "nu"), *, mesh: str | None = None,
           markers=None, budget: float = 4.0, dt: float = 0.01, noise: float = 0.5,
           modes=("displacement",), tilts=(0.0,), nuisance=(), guess: dict | None = None,
           seeds: int = 2, seed: int = 0, full_scale: dict | None = None,
           cg_iters: int = 8) -> Design:
    """Choose the candidate excitation of ``budget`` seconds that maximises the information
    about ``fit`` (see the module docstring); returns the :class:`Design`.

    Args:
      markers: (M, 3) marker rest positions (mm), default :func:`default_markers`.
      modes: the cable modes the rig has; tilts: the gravity tilts (deg) it can set.
      nuisance: nuisance parameters the fit will estimate too (see :data:`NUISANCE`).
      guess: parameter values to design at (default the scene's nominal ones).
      seeds: random level sequences per (segment, amplitude); full_scale: per-mode command
        full scale (default :data:`FULL_SCALE`).
    """
    fit, nuisance = tuple(fit), tuple(nuisance)
    bad = [k for k in fit if k not in PARAM_NAMES] + [k for k in nuisance if k not in NUISANCE]
    if bad:
        raise ValueError(f"cannot design for {bad}: fitted parameters are {list(PARAM_NAMES)}, "
                         f"nuisance parameters {list(NUISANCE)}")
    if not fit:
        raise ValueError("nothing to design for: no fitted parameter")
    unknown = [m for m in modes if m not in CABLE_MODES]
    if unknown or not modes:
        raise ValueError(f"cable modes must be among {list(CABLE_MODES)}, got {list(modes)}")
    steps = int(round(budget / dt))
    if steps < 10:
        raise ValueError(f"a budget of {budget} s is under 10 steps of {dt} s")
    if not tilts:
        raise ValueError("no gravity orientation given (tilts)")
    scale = dict(FULL_SCALE, **(full_scale or {}))
    mesh = mesh or f"{scene}_coarse"
    mr = default_markers(scene) if markers is None else np.asarray(markers, float)
    guess = dict(guess or {})
    Params.create(**{k: v for k, v in guess.items() if k in PARAM_NAMES})  # names a bad value
    names_all = fit + nuisance
    rows = []
    for mode in modes:
        specs, cmds, gravs = [], [], []
        for tilt in tilts:
            for seg in SEGMENTS:
                for amp in AMPLITUDES:
                    for k in range(seeds):
                        s = seed + 1000 * len(specs) + k
                        names, c = candidate_commands(scene, mode, steps, seg, amp * scale[mode],
                                                      s)
                        specs.append(dict(cable_mode=mode, tilt_deg=float(tilt), segment=seg,
                                          amplitude=amp * scale[mode], seed=s))
                        cmds.append(c)
                        gravs.append(tilt_gravity(tilt))
        placeholder = Experiment(scene=scene, mesh=mesh, kind="dynamic", cable_names=names,
                                 commands=cmds[0], markers=np.zeros((steps, len(mr), 3)),
                                 marker_rest=mr, dt=dt, cable_mode=mode, marker_noise=noise)
        model = build_model(placeholder, cg_iters=cg_iters)
        values = nominal_values(model)
        values.update(guess)
        dtype = model.body.rest_x.dtype
        f = compile_fn(jax.vmap(lambda c, g, m=model, v=values: fisher(m, v, names_all, c, g,
                                                                        noise=noise)))
        F = np.asarray(f(jnp.asarray(np.stack(cmds), dtype), jnp.asarray(np.stack(gravs), dtype)))
        layout = _directions(model, names_all)
        for spec, c, Fi in zip(specs, cmds, F, strict=True):
            if not np.all(np.isfinite(Fi)):
                continue  # a candidate the simulator cannot run is no candidate
            cov = marginal(Fi, layout, fit)
            sign, logdet = np.linalg.slogdet(cov)
            rel = np.sqrt(np.clip(np.diag(cov), 0, None))
            sig = {k: float(rel[i] * values[k]) if PARAM_SPACE[k][0] == "log" else float(rel[i])
                   for i, k in enumerate(fit)}
            rows.append(dict(spec, log_det_info=float(-logdet) if sign > 0 else -np.inf,
                             sigma=sig, commands=c, names=names))
    if not rows:
        raise ValueError("no candidate excitation could be simulated")
    order = sorted(range(len(rows)), key=lambda i: -rows[i]["log_det_info"])
    best = rows[order[0]]
    table = [{k: v for k, v in rows[i].items() if k not in ("commands", "names")} for i in order]
    return Design(scene=scene, mesh=mesh, fit=fit, nuisance=nuisance,
                  guess={k: float(values[k]) for k in fit},  # the same in every mode
                  cable_mode=best["cable_mode"], gravity=tilt_gravity(best["tilt_deg"]),
                  tilt_deg=best["tilt_deg"], cable_names=tuple(best["names"]),
                  commands=np.asarray(best["commands"]), dt=dt, marker_rest=mr,
                  marker_noise=noise, sigma=best["sigma"], candidates=table)
