"""Shared pieces of the environments: configs with checked overrides, the episode and auto-reset
wrappers.

Brax's ``AutoResetWrapper`` swaps in the cached first state of each env when it is done, so
anything drawn at reset (goals, targets) would never be redrawn. :class:`AutoResetWrapper`
here calls ``reset`` with a fresh key for the envs that are done (as mujoco_playground's
``BraxAutoResetWrapper(full_reset=True)``) and keeps the episode bookkeeping of Brax's
``EpisodeWrapper``. :func:`wrap_for_training` is the ``wrap_env_fn`` given to ``ppo.train``.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers import training as brax_training
from brax.envs.wrappers.training import DomainRandomizationVmapWrapper, VmapWrapper

#: info keys owned by the wrappers (never replaced by a reset's values)
_EPISODE_KEYS = ("steps", "truncation", "episode_done", "episode_metrics", "reset_rng")

#: config field → :class:`~tripod.fem.types.Params` field randomised at every reset as
#: ``p · (1 + s·U(−1, 1))`` for a spread s in [0, 1) (domain randomisation)
RANDOMIZE = {"randomize_E": "E", "randomize_nu": "nu", "randomize_friction": "friction"}


def check_spreads(cfg) -> None:
    """Raise ValueError unless every ``randomize_*`` field of ``cfg`` lies in [0, 1)."""
    for k in RANDOMIZE:
        if hasattr(cfg, k) and not 0.0 <= getattr(cfg, k) < 1.0:
            raise ValueError(f"{type(cfg).__name__}.{k} must lie in [0, 1), got "
                             f"{getattr(cfg, k)}")


def hyper_values(cfg, keys, hyper: dict | None = None) -> dict:
    """float32 values of the env's traceable config fields ``keys``: ``hyper[k]`` (a number
    or a traced array, e.g. a swept hyperparameter) where given, else the config's value."""
    hyper = hyper or {}
    unknown = sorted(set(hyper) - set(keys))
    if unknown:
        raise ValueError(f"{type(cfg).__name__}: {unknown} cannot be set per reset; "
                         f"traceable keys: {list(keys)}")
    return {k: jnp.asarray(hyper[k] if k in hyper else getattr(cfg, k), jnp.float32)
            for k in keys}


def randomize_params(params, rng: jax.Array, h: dict):
    """Draw one copy's physical parameters: each ``RANDOMIZE`` field present in ``h`` is
    scaled by ``1 + s·U(−1, 1)`` (ν kept below 0.49). A spread of 0 returns the value exactly."""
    keys = jax.random.split(rng, len(RANDOMIZE))
    new = {}
    for key, (ck, field) in zip(keys, RANDOMIZE.items(), strict=True):
        if ck in h:
            u = jax.random.uniform(key, (), jnp.float32, -1.0, 1.0)
            new[field] = (getattr(params, field) * (1.0 + h[ck] * u)).astype(
                getattr(params, field).dtype)
    if "nu" in new:
        new["nu"] = jnp.minimum(new["nu"], 0.49).astype(params.nu.dtype)
    return params.replace(**new)


def apply_overrides(cfg, overrides: dict | None):
    """``dataclasses.replace`` with a clear error for unknown keys and wrong types.

    Values given as strings (from the command line) are parsed as JSON when the field is not a
    string (``"0.5"`` → 0.5, ``"true"`` → True, ``"[1, 2]"`` → [1, 2]).
    """
    if not overrides:
        return cfg
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    unknown = [k for k in overrides if k not in fields]
    if unknown:
        raise ValueError(f"unknown {type(cfg).__name__} keys {unknown}; known: {sorted(fields)}")
    kw = {}
    for k, v in overrides.items():
        cur = getattr(cfg, k)
        if isinstance(v, str) and not isinstance(cur, str):
            try:
                v = json.loads(v)
            except json.JSONDecodeError:
                raise ValueError(f"{type(cfg).__name__}.{k}: cannot parse {v!r}") from None
        if isinstance(cur, bool) and not isinstance(v, bool):
            raise ValueError(f"{type(cfg).__name__}.{k} must be true/false, got {v!r}")
        if isinstance(cur, (int, float)) and not isinstance(cur, bool):
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"{type(cfg).__name__}.{k} must be a number, got {v!r}")
            v = type(cur)(v) if isinstance(cur, float) else v
        if isinstance(cur, tuple) and isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kw[k] = v
    return dataclasses.replace(cfg, **kw)


def as_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


class EpisodeWrapper(brax_training.EpisodeWrapper):
    """Brax's ``EpisodeWrapper`` with one dtype for its done flags.

    Brax draws ``truncation`` and ``episode_done`` in the default float at reset (float64
    under x64) but returns them in ``done``'s dtype from step, so a step compiled for the
    reset's state compiled again for its own output. Here reset returns them in ``done``'s
    dtype too (a no-op in float32)."""

    def reset(self, rng: jax.Array) -> State:
        state = super().reset(rng)
        for k in ("truncation", "episode_done"):
            state.info[k] = state.info[k].astype(state.done.dtype)
        return state


class AutoResetWrapper(Wrapper):
    """Reset done envs with ``env.reset`` and a fresh key (new goals), keep episode metrics.

    Wraps a batched env (``VmapWrapper`` → ``EpisodeWrapper``). Each step it also computes a
    reset for every env and selects it where done (the reset is cheap: a cached settled state
    and a goal draw), so no env ever replays its first episode.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["reset_rng"] = jax.vmap(lambda k: jax.random.split(k)[0])(rng)
        return state

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:
            state.info["steps"] = jnp.where(state.done, jnp.zeros_like(state.info["steps"]),
                                            state.info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        keys = jax.vmap(jax.random.split)(state.info["reset_rng"])
        fresh = self.env.reset(keys[:, 1])
        done = state.done

        def pick(new, old):
            d = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
            return jnp.where(d > 0, new, old)

        ps = jax.tree_util.tree_map(pick, fresh.pipeline_state, state.pipeline_state)
        obs = pick(fresh.obs, state.obs)
        info = dict(state.info)
        for k, v in fresh.info.items():
            if k not in _EPISODE_KEYS:
                info[k] = jax.tree_util.tree_map(pick, v, state.info[k])
        info["reset_rng"] = keys[:, 0]
        return state.replace(pipeline_state=ps, obs=obs, info=info)


def wrap_for_training(env: Env, episode_length: int = 1000, action_repeat: int = 1,
                      randomization_fn=None) -> Wrapper:
    """Vmap → Episode → full-reset AutoReset (the ``wrap_env_fn`` for ``ppo.train``)."""
    if randomization_fn is not None:
        env = DomainRandomizationVmapWrapper(env, randomization_fn)
    else:
        env = VmapWrapper(env)
    env = EpisodeWrapper(env, episode_length, action_repeat)
    return AutoResetWrapper(env)
