"""Training: configs and presets (:mod:`~tripod.train.config`), Brax PPO runs
(:mod:`~tripod.train.ppo`), checkpoints and policy loading (:mod:`~tripod.train.checkpoints`),
evaluation on the study's protocol (:mod:`~tripod.train.evaluate`), PPO vmapped over
configurations (:mod:`~tripod.train.batched`) and sweeps (:mod:`~tripod.train.sweep`), and the
jax compatibility layer for brax 0.14.2 (:mod:`~tripod.train.compat`). Nothing is imported at
package import."""
