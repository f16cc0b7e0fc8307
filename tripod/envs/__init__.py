"""Brax environments of the robot and their registry.

``make(name, **overrides)`` builds a registered env from its locked default config with
overrides (unknown keys or bad values raise ``ValueError``); ``ENVS`` lists the names.
An env's module is imported when the env is first looked up.
"""

from __future__ import annotations

import importlib

from tripod.envs.base import apply_overrides

#: name → (module, env class, config class)
_REGISTRY = {
    "TripodWalk": ("tripod.envs.walk", "TripodWalk", "WalkConfig"),
    "TripodTrack": ("tripod.envs.walk", "TripodTrack", "TrackConfig"),
    "TripodLeg": ("tripod.envs.leg", "TripodLeg", "LegConfig"),
}
ENVS = tuple(_REGISTRY)


def lookup(name: str):
    """``(env class, config class)`` of a registered env (its module imported on demand)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; registered: {list(ENVS)}")
    mod, cls, cfg = _REGISTRY[name]
    m = importlib.import_module(mod)
    return getattr(m, cls), getattr(m, cfg)


def default_config(name: str):
    """The locked default config of an env."""
    return lookup(name)[1]()


def make_config(name: str, overrides: dict | None = None):
    """The default config of env ``name`` with overrides (clear errors on unknown keys)."""
    return apply_overrides(default_config(name), overrides)


def make(name: str, overrides: dict | None = None, *, scene=None, **kw):
    """Build env ``name`` with config overrides (dict and/or keywords). ``scene``: an already
    built scene of the same physics config to reuse (skips building and settling it again;
    the walk envs check its mesh, CG iterations and friction model against the config)."""
    cls, _ = lookup(name)
    cfg = make_config(name, {**(overrides or {}), **kw})
    return cls(cfg) if scene is None else cls(cfg, scene=scene)
