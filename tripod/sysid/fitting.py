"""The fit: bounded parameter transform, random starts under ``vmap``, Levenberg–Marquardt (or
optax L-BFGS / Adam), and the Gauss–Newton uncertainty (see :mod:`tripod.sysid`)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from tripod.fem import pipeline
from tripod.sysid.model import PARAM_SPACE, Model, nominal_values, residuals, to_host

OPTIMIZERS = ("lm", "lbfgs", "adam")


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
    start_values = [to_host({**fixed, **tr.to_values(z[j])}) for j in range(len(final))]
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
