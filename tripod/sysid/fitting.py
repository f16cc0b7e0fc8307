"""The fit: bounded parameter transform, random starts under ``vmap``, Levenberg–Marquardt (or
optax L-BFGS / Adam), and the Gauss–Newton uncertainty (see :mod:`tripod.sysid`)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from tripod.fem import pipeline
from tripod.sysid.model import (
    NUISANCE,
    PARAM_SPACE,
    Model,
    compile_fn,
    initial_frame,
    jacobian,
    n_residuals,
    nominal_values,
    residuals_of,
    simulate_raw,
    simulation_index,
    to_host,
)

OPTIMIZERS = ("lm", "lbfgs", "adam")
#: A fit counts as converged when its χ² stopped falling *and* a full Gauss–Newton step from
#: the result would lower χ² by less than this: parameters within ≈ 1σ of the minimum. (A
#: stalled Levenberg–Marquardt, every trial rejected, also stops χ² from falling.)
GN_GAIN_TOL = 1.0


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
      rtol, chi2_tol: stop when the best start's χ² (Σ r², the residuals in noise units)
        fell by less than ``max(chi2_tol, rtol · χ²)`` over a chunk. An absolute tolerance
        because what matters is the likelihood: with 12,600 marker residuals a relative 1e-4
        of the loss is 1.3 units of χ², i.e. parameters still about 1σ from the minimum (a
        fit stopped there was 18 % off in E at χ²/n = 1.06); 0.1 leaves them ≈ 0.3σ away at
        most. (Waiting for every start stalled on slow starts: 44 iterations instead of 8.)
      marker_weight, tension_weight: weights of the two residual groups.
      cg_iters: CG iterations of the fitting simulator (of the models ``run_fit`` builds; see
        :func:`~tripod.sysid.model.build_model`).
      damping: Levenberg–Marquardt's starting λ (relative to diag JᵀJ; ×1/3 after an
        accepted step, ×4 after a rejected one). 1 damps the first steps: an undamped
        Gauss–Newton first step (λ = 1e-3) from 3× off in E threw ν to its bound in a
        two-experiment lab fit (13 parameters) and stalled there; with 1 it converged in 12
        iterations.
      marker_offset_prior: 1σ (mm) of the Gaussian prior on fitted ``marker_offsets``: a
        common shift of all markers is the camera frame's translation, and the prior (far
        wider than what the tracks determine, ≈ 0.5 mm / √samples) makes that split unique
        instead of leaving Levenberg–Marquardt a flat direction.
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
    rtol: float = 1e-6
    chi2_tol: float = 0.1
    marker_weight: float = 1.0
    tension_weight: float = 1.0
    cg_iters: int = 16
    damping: float = 1.0
    marker_offset_prior: float = 5.0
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
        if not self.marker_offset_prior > 0:
            raise ValueError(f"FitConfig.marker_offset_prior must be positive, got "
                             f"{self.marker_offset_prior}")
        if not self.damping > 0:
            raise ValueError(f"FitConfig.damping must be positive, got {self.damping}")
        if not self.spread >= 1:
            raise ValueError(f"FitConfig.spread must be >= 1, got {self.spread}")

    def bound(self, name: str):
        kind, lo, hi = PARAM_SPACE[name]
        lo, hi = self.bounds.get(name, (lo, hi))
        return kind, float(lo), float(hi)


class _Transform:
    """Bounded transform between the physical values of every experiment of a fit and one
    unconstrained flat vector z.

    Layout of z: the shared (physical) parameters of ``cfg.fit`` first, then for each
    experiment its own copy of the fitted nuisance parameters (:data:`NUISANCE`).
    """

    def __init__(self, cfg: FitConfig, models):
        shared = [k for k in cfg.fit if k not in NUISANCE]
        own = [k for k in cfg.fit if k in NUISANCE]
        self.slots = [(k, None, models[0].shape(k), cfg.bound(k)) for k in shared]
        for j, m in enumerate(models):
            self.slots += [(k, j, m.shape(k), cfg.bound(k)) for k in own]
        self.n_exp = len(models)
        self.names = list(cfg.fit)
        sizes = [int(np.prod(shape)) for _, _, shape, _ in self.slots]
        starts = np.cumsum([0] + sizes)
        #: z entries the simulation depends on (not the observation parameters)
        self.sim_index = simulation_index([(k, shape) for k, _, shape, _ in self.slots])
        self.spans = [(k, j, starts[i], sizes[i]) for i, (k, j, _, _) in enumerate(self.slots)]

    def to_values(self, z) -> list[dict]:
        """One dict of fitted values per experiment (shared ones repeated)."""
        out = [{} for _ in range(self.n_exp)]
        i = 0
        for k, j, shape, (kind, lo, hi) in self.slots:
            size = int(np.prod(shape))
            f = jax.nn.sigmoid(z[..., i:i + size])
            i += size
            v = jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * f) if kind == "log" \
                else lo + (hi - lo) * f
            v = v.reshape(v.shape[:-1] + shape)
            for jj in (range(self.n_exp) if j is None else (j,)):
                out[jj][k] = v
        return out

    def to_z(self, values: list[dict]) -> np.ndarray:
        zs = []
        for k, j, shape, (kind, lo, hi) in self.slots:
            v = np.broadcast_to(np.asarray(values[j or 0][k], float), shape).reshape(-1)
            if np.any(v <= lo) or np.any(v >= hi):
                raise ValueError(f"initial {k} = {v.tolist()} violates its bounds ({lo}, {hi})")
            f = (np.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if kind == "log" \
                else (v - lo) / (hi - lo)
            zs.append(np.log(f) - np.log1p(-f))
        return np.concatenate(zs)

    def combine(self, per_exp: list[dict]) -> dict:
        """Report form: shared values once; a nuisance value per experiment as a list (or as
        the value itself when the fit has one experiment)."""
        out = dict(per_exp[0])
        if self.n_exp > 1:
            for k in self.names:
                if k in NUISANCE:
                    out[k] = [v[k] for v in per_exp]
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
    gn_gain: float
    seconds: float
    compile_seconds: float
    n_residuals: int
    reduced_chi2: float

    def summary(self) -> dict:
        def clean(d):
            return {k: (np.asarray(v).tolist()) for k, v in d.items()}
        return dict(values=clean(self.values), sigma=clean(self.sigma), loss=self.loss,
                    iterations=self.iterations, converged=self.converged,
                    gn_gain=self.gn_gain,
                    seconds=round(self.seconds, 2), compile_seconds=round(self.compile_seconds, 2),
                    n_residuals=self.n_residuals, reduced_chi2=self.reduced_chi2,
                    start_values=[clean(v) for v in self.start_values],
                    start_losses=np.asarray(self.start_losses).tolist())


def fit(model: Model | Sequence[Model], cfg: FitConfig, progress: bool = True) -> FitResult:
    """Fit ``cfg.fit`` to one experiment or to several at once (see the module docstring).

    With several models, the physical parameters are shared and each experiment has its own
    nuisance parameters (:data:`NUISANCE`); the residuals of all experiments (each in its own
    noise units) are fitted together.
    """
    t_start = time.perf_counter()
    models = [model] if isinstance(model, Model) else list(model)
    if not models:
        raise ValueError("fit needs at least one experiment")
    if "time_shift" in cfg.fit:
        lacking = [j for j, m in enumerate(models) if m.experiment.marker_times is None]
        if lacking:
            raise ValueError(f"time_shift needs marker_times (a marker clock); experiments "
                             f"{lacking} have one marker row per command row")
    tr = _Transform(cfg, models)
    bases = []
    for m in models:
        b = nominal_values(m)
        for k in cfg.fit:  # a fitted nuisance starts at "none"
            b.setdefault(k, np.zeros(m.shape(k)) if m.shape(k) else 0.0)
        b.update(cfg.fixed)
        if {"frame_rotation", "frame_translation"} & (set(cfg.fit) - set(cfg.init)):
            # a fitted camera frame starts at the rigid alignment of the first samples
            known = None if "frame_rotation" in cfg.fit else b.get("frame_rotation")
            w, t = initial_frame(m, dict(b, **cfg.init), known)
            if "frame_rotation" in cfg.fit:
                b["frame_rotation"] = w
            if "frame_translation" in cfg.fit:
                b["frame_translation"] = t
        bases.append(b)
    init = [dict(b, **cfg.init) for b in bases]
    rng = np.random.default_rng(cfg.seed)
    starts = [init]
    for _ in range(cfg.starts - 1):
        draw = {}
        for k in cfg.fit:  # one draw per parameter, shared by the experiments
            kind, lo, hi = cfg.bound(k)
            u = rng.uniform(-1, 1, models[0].shape(k))
            draw[k] = (kind, lo, hi, u)
        one = []
        for v0 in init:
            v = dict(v0)
            for k, (kind, lo, hi, u) in draw.items():
                x = np.asarray(v0[k], float)
                u = np.broadcast_to(u, x.shape) if np.ndim(u) == 0 else \
                    np.resize(u, x.shape)  # another experiment's count of cables or markers
                x = x * np.exp(u * math.log(cfg.spread)) if kind == "log" \
                    else x + u * cfg.spread_lin
                eps = 1e-6 * (hi - lo)
                v[k] = np.clip(x, lo + eps, hi - eps)
            one.append(v)
        starts.append(one)
    z_init = jnp.asarray(np.stack([tr.to_z(v) for v in starts]), models[0].body.rest_x.dtype)
    fixed = [{k: v for k, v in b.items() if k not in cfg.fit} for b in bases]

    def sim_fn(z):  # the rollouts: depend on z[tr.sim_index] only
        per = tr.to_values(z)
        return [simulate_raw(m, {**f, **v}) for m, f, v in zip(models, fixed, per, strict=True)]

    def post_fn(z, sims):  # what the lab records of them, and the residuals
        per = tr.to_values(z)
        return _residual_vector(models, [{**f, **v} for f, v in zip(fixed, per, strict=True)],
                                sims, cfg)

    def res_fn(z):
        return post_fn(z, sim_fn(z))

    def jac_fn(z):
        return jacobian(sim_fn, post_fn, z, tr.sim_index)

    def loss_fn(z):
        return 0.5 * jnp.mean(res_fn(z) ** 2)

    n_total = int(jax.eval_shape(res_fn, z_init[0]).shape[0])

    if cfg.optimizer == "lbfgs":
        opt = optax.lbfgs()
    elif cfg.optimizer == "adam":
        opt = optax.adam(cfg.learning_rate)
    else:
        opt = _levenberg_marquardt(res_fn, jac_fn, cfg.damping)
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

    chunk_b = compile_fn(jax.vmap(chunk, out_axes=(0, 0, 1)))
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
        n2 = 2.0 * n_total  # loss = ½ mean(r²) → χ² = 2 n loss
        if i > 0 and n2 * abs(best_before - best_now) < max(cfg.chi2_tol,
                                                           cfg.rtol * n2 * abs(best_now)):
            converged = True
            break
    bar.close()
    history = np.concatenate(hist, axis=0)
    final = np.asarray(compile_fn(jax.vmap(loss_fn))(z))
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    per_start = [[to_host({**f, **v}) for f, v in zip(fixed, tr.to_values(z[j]), strict=True)]
                 for j in range(len(final))]
    start_values = [tr.combine(v) for v in per_start]
    values = start_values[best]
    sigma, chi2, n, gain = _gauss_newton_sigma(models, per_start[best], tr, cfg)
    return FitResult(values=values, sigma=sigma, loss=float(final[best]), history=history,
                     start_values=start_values, start_losses=final,
                     iterations=len(history), converged=converged and gain < GN_GAIN_TOL,
                     gn_gain=gain,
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

    def __init__(self, res_fn, jac_fn, damping0: float = 1.0):
        self.res_fn, self.jac_fn = res_fn, jac_fn  # jac_fn(z) → (r, J (n, p))
        self.damping0 = damping0

    def init(self, z):
        return _LMState(damping=jnp.asarray(self.damping0, z.dtype))

    def update(self, z, state):
        r, J = self.jac_fn(z)  # (n,), (n, p)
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


def _gauss_newton_sigma(models, per_exp: list[dict], tr: _Transform, cfg: FitConfig):
    """1σ of the fitted parameters from ``s² (JᵀJ)⁻¹`` (J in physical units, forward mode;
    the nuisance parameters are marginalised, i.e. their uncertainty widens the others').
    Returns ``(σ, s², n, gain)`` with ``gain = rᵀ J (JᵀJ)⁺ Jᵀ r`` the χ² a full Gauss–Newton
    step would remove (how far from its minimum the fit stopped)."""
    dtype = models[0].body.rest_x.dtype
    p0 = jnp.concatenate([jnp.asarray(per_exp[j or 0][k], dtype).reshape(-1)
                          for k, j, _, _ in tr.slots])

    def values(p):
        vals = [dict(v) for v in per_exp]
        for (k, j, shape, _), (_, _, i, size) in zip(tr.slots, tr.spans, strict=True):
            for jj in (range(tr.n_exp) if j is None else (j,)):
                vals[jj][k] = p[i:i + size].reshape(shape)
        return vals

    def sim(p):
        return [simulate_raw(m, v) for m, v in zip(models, values(p), strict=True)]

    r, J = compile_fn(lambda p: jacobian(sim, lambda q, s: _residual_vector(
        models, values(q), s, cfg), p, tr.sim_index))(p0)
    r, J = np.asarray(r, float), np.asarray(J, float)
    n = sum(n_residuals(m, cfg.tension_weight) for m in models)
    k = J.shape[1]
    chi2 = float(r @ r / max(n - k, 1))
    scale = np.linalg.norm(J, axis=0)  # columns in mm, rad, kPa, …: equilibrate before pinv
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale
    info_inv = np.linalg.pinv(Js.T @ Js)
    g = Js.T @ r
    gain = float(g @ info_inv @ g)
    cov = chi2 * info_inv / np.outer(scale, scale)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    per = [{} for _ in models]
    i = 0
    for name, j, shape, _ in tr.slots:
        size = int(np.prod(shape))
        v = sd[i:i + size].reshape(shape).tolist() if shape else float(sd[i])
        i += size
        for jj in (range(tr.n_exp) if j is None else (j,)):
            per[jj][name] = v
    return tr.combine(per), chi2, n, gain


def _residual_vector(models, values: list[dict], sims, cfg: FitConfig):
    """All experiments' residuals of the simulations ``sims`` (one ``simulate_raw`` result per
    experiment), with the prior of fitted marker offsets."""
    r = [residuals_of(m, v, mk, ten, cfg.marker_weight, cfg.tension_weight)
         for m, v, (mk, ten) in zip(models, values, sims, strict=True)]
    if "marker_offsets" in cfg.fit:
        r += [jnp.reshape(v["marker_offsets"], -1) / cfg.marker_offset_prior for v in values]
    return jnp.concatenate(r)
