"""The fit: bounded parameter transform, random starts under ``vmap``, Levenberg–Marquardt (or
optax L-BFGS / Adam), and the Gauss–Newton uncertainty (see :mod:`tripod.sysid`)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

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

    def flat_values(self, z):
        """The physical value of every entry of z (..., p), in z's layout: a sigmoid onto
        (lo, hi), linear or logarithmic, entry by entry."""
        vals = []
        for (_, _, _, (kind, lo, hi)), (_, _, i, size) in zip(self.slots, self.spans,
                                                               strict=True):
            f = jax.nn.sigmoid(z[..., i:i + size])
            vals.append(jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * f)
                        if kind == "log" else lo + (hi - lo) * f)
        return jnp.concatenate(vals, axis=-1)

    def to_values(self, z) -> list[dict]:
        """One dict of fitted values per experiment (shared ones repeated)."""
        flat = self.flat_values(z)
        out = [{} for _ in range(self.n_exp)]
        for (k, j, shape, _), (_, _, i, size) in zip(self.slots, self.spans, strict=True):
            v = flat[..., i:i + size]
            v = v.reshape(v.shape[:-1] + shape)
            for jj in (range(self.n_exp) if j is None else (j,)):
                out[jj][k] = v
        return out

    def value_derivative(self, z) -> np.ndarray:
        """d value / d z (p,) of every entry of z (p,): the transform is elementwise, so one
        forward-mode product with ones gives the whole diagonal of its Jacobian."""
        z = jnp.asarray(z)
        return np.asarray(jax.jvp(self.flat_values, (z,), (jnp.ones_like(z),))[1], float)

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
    # every start's (r, J) by forward mode: Levenberg–Marquardt's only compiled program, and
    # the Gauss–Newton uncertainty and the final losses of any optimizer
    jac_b = compile_fn(jax.vmap(jac_fn))
    bar = tqdm(total=cfg.max_iters, desc="sysid fit", disable=not progress, leave=False)
    if cfg.optimizer == "lm":
        z, r, J, history, converged, compile_s = _levenberg_marquardt(jac_b, z_init, cfg,
                                                                      n_total, bar)
    else:
        z, history, converged, compile_s = _optax_fit(loss_fn, z_init, cfg, n_total, bar)
        r, J = (np.asarray(a, float) for a in jac_b(z))
    bar.close()
    final = _losses(r)
    best = int(np.argmin(final))
    per_start = [[to_host({**f, **v}) for f, v in zip(fixed, tr.to_values(z[j]), strict=True)]
                 for j in range(len(final))]
    start_values = [tr.combine(v) for v in per_start]
    values = start_values[best]
    sigma, chi2, n, gain = _gauss_newton_sigma(models, tr, cfg, np.asarray(z[best], float),
                                               r[best], J[best])
    return FitResult(values=values, sigma=sigma, loss=float(final[best]), history=history,
                     start_values=start_values, start_losses=final,
                     iterations=len(history), converged=converged and gain < GN_GAIN_TOL,
                     gn_gain=gain,
                     seconds=time.perf_counter() - t_start, compile_seconds=compile_s,
                     n_residuals=n, reduced_chi2=chi2)


def _losses(r) -> np.ndarray:
    """½ mean(r²) per start of residuals r (S, n); a non-finite loss is +inf."""
    loss = 0.5 * np.mean(np.asarray(r, float) ** 2, axis=-1)
    return np.where(np.isfinite(loss), loss, np.inf)


def _stalled(vals: np.ndarray, n_total: int, cfg: FitConfig) -> bool:
    """Whether the best start's χ² fell by less than the tolerance over one chunk of
    iterations ``vals`` (iters, S) of the loss ½ mean(r²) (χ² = 2 n loss)."""
    if not np.any(np.isfinite(vals[-1])):
        raise pipeline.SimulationError("every start's loss is non-finite")
    best_now = np.nanmin(np.where(np.isfinite(vals[-1]), vals[-1], np.nan))
    best_before = np.nanmin(np.where(np.isfinite(vals[0]), vals[0], np.nan))
    n2 = 2.0 * n_total
    return bool(n2 * abs(best_before - best_now) < max(cfg.chi2_tol,
                                                       cfg.rtol * n2 * abs(best_now)))


def _levenberg_marquardt(jac_b, z, cfg: FitConfig, n_total: int, bar):
    """Levenberg–Marquardt on the residual vector of every start (Jacobian by forward mode).

    For the handful of parameters of a system identification the Gauss–Newton model of the
    least-squares loss converges in a few iterations where first-order methods need tens. Each
    iteration solves ``(JᵀJ + λ diag JᵀJ) δ = −Jᵀr`` per start (host, float64) and evaluates
    r and J at the trial point in one compiled call: an accepted trial (loss decreased) moves
    z there and keeps its J for the next step, λ ×1/3; a rejected one leaves z, r, J and
    raises λ ×4. The result's r and J are those at the returned z.

    Args:
      jac_b: z (S, p) → (r (S, n), J (S, n, p)), the compiled vmapped :func:`jacobian`.
      z: (S, p) starting points (transform space).
    Returns:
      ``(z, r, J, history (iters, S), converged, compile_seconds)``; ``history`` holds the
      loss ½ mean(r²) at the start of each iteration.
    """
    dtype = np.dtype(z.dtype)  # the model's: z is evaluated, and kept, in it
    t0 = time.perf_counter()
    r, J = (np.asarray(a, float) for a in jac_b(z))
    compile_s = time.perf_counter() - t0
    z = np.asarray(z)
    loss = _losses(r)
    lam = np.full(z.shape[0], float(cfg.damping))
    hist, converged = [], False
    for i in range(-(-cfg.max_iters // cfg.check_every)):
        vals = []
        for _ in range(cfg.check_every):
            vals.append(loss.copy())
            z_t = (z + _lm_steps(r, J, lam)).astype(dtype)
            r_t, J_t = (np.asarray(a, float) for a in jac_b(z_t))
            loss_t = _losses(r_t)
            ok = np.isfinite(loss_t) & (loss_t < loss)
            z = np.where(ok[:, None], z_t, z)
            r = np.where(ok[:, None], r_t, r)
            J = np.where(ok[:, None, None], J_t, J)
            loss = np.where(ok, loss_t, loss)
            lam = np.clip(np.where(ok, lam / 3.0, lam * 4.0), 1e-9, 1e9)
            bar.update(1)
        vals = np.stack(vals)
        hist.append(vals)
        bar.set_postfix(loss=f"{np.nanmin(vals[-1]):.4g}")
        if _stalled(vals, n_total, cfg) and i > 0:
            converged = True
            break
    return z, r, J, np.concatenate(hist, axis=0), converged, compile_s


def _lm_steps(r, J, lam):
    """Marquardt steps (S, p) for residuals r (S, n), Jacobians J (S, n, p), damping λ (S,);
    a start whose system is singular or non-finite gets a NaN step (rejected)."""
    g = np.einsum("snp,sn->sp", J, r)
    H = np.einsum("snp,snq->spq", J, J)
    d = np.diagonal(H, axis1=1, axis2=2)
    A = H + lam[:, None, None] * (np.eye(H.shape[-1])
                                  * (d + 1e-12 * d.max(axis=1, keepdims=True))[:, None, :])
    out = np.full(g.shape, np.nan)
    for s in range(len(g)):  # starts (a handful), host linear algebra of p × p
        if np.all(np.isfinite(A[s])) and np.all(np.isfinite(g[s])):
            try:
                out[s] = -np.linalg.solve(A[s], g[s])
            except np.linalg.LinAlgError:
                pass
    return out


def _optax_fit(loss_fn, z, cfg: FitConfig, n_total: int, bar):
    """optax L-BFGS or Adam on the loss (reverse-mode gradients through the rollouts), every
    start at once (vmap), in jitted chunks of ``check_every`` iterations.
    Returns ``(z, history (iters, S), converged, compile_seconds)``."""
    opt = optax.lbfgs() if cfg.optimizer == "lbfgs" else optax.adam(cfg.learning_rate)
    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    def one_iter(carry, _):
        z, state = carry
        if cfg.optimizer == "lbfgs":
            value, grad = value_and_grad(z, state=state)
            upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss_fn)
        else:
            value, grad = jax.value_and_grad(loss_fn)(z)
            upd, state = opt.update(grad, state, z)
        return (optax.apply_updates(z, upd), state), value

    def chunk(z, state):
        (z, state), vals = jax.lax.scan(one_iter, (z, state), None, length=cfg.check_every)
        return z, state, vals

    chunk_b = compile_fn(jax.vmap(chunk, out_axes=(0, 0, 1)))
    state = jax.vmap(opt.init)(z)
    hist, converged, compile_s = [], False, 0.0
    t0 = time.perf_counter()
    for i in range(-(-cfg.max_iters // cfg.check_every)):
        z, state, vals = chunk_b(z, state)
        vals = np.asarray(vals)
        if i == 0:
            compile_s = time.perf_counter() - t0
        hist.append(vals)
        bar.update(cfg.check_every)
        bar.set_postfix(loss=f"{np.nanmin(vals[-1]):.4g}")
        if _stalled(vals, n_total, cfg) and i > 0:
            converged = True
            break
    return z, np.concatenate(hist, axis=0), converged, compile_s


def _gauss_newton_sigma(models, tr: _Transform, cfg: FitConfig, z, r, J):
    """1σ of the fitted parameters from ``s² (JᵀJ)⁻¹`` at the point z (p,) of transform
    space, with the residuals r (n,) there and their Jacobian J = ∂r/∂z (n, p), turned into
    physical units by the transform's derivative (the nuisance parameters are marginalised,
    i.e. their uncertainty widens the others'). Returns ``(σ, s², n, gain)`` with
    ``gain = rᵀ J (JᵀJ)⁺ Jᵀ r`` the χ² a full Gauss–Newton step would remove (how far from
    its minimum the fit stopped; the same in either units)."""
    J = np.asarray(J, float) / tr.value_derivative(z)[None, :]
    r = np.asarray(r, float)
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
