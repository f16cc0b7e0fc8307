"""Training (:mod:`tripod.train.ppo`, ``python -m tripod.train``: Brax PPO with presets,
checkpoints and a policy loader), the jax compatibility layer for brax 0.14.2
(:mod:`tripod.train.compat`) and system identification (:mod:`tripod.train.sysid`).
Batched sweeps (issue #6) are not built yet. Nothing is imported at package import."""
