# TripodWalk: reward-term scales, success bonus and domain randomisation of E and μ, vmapped in
# one compiled group (16 configurations × 64 envs = 1,024 robots per step). Long on a 2-core CPU
# (≈ 400 env-steps/s for all configurations together); sized for a GPU:
#   python -m tripod.sweep experiments/sweeps/walk_rewards.yaml
name: walk-rewards
env: TripodWalk
preset: cpu
env_config: {obs_goal_relative: true, obs_velocity: true}
ppo: {num_timesteps: 2000000, num_envs: 64, batch_size: 64, num_minibatches: 8,
      unroll_length: 16, num_evals: 10, num_eval_envs: 32}
seeds: [0, 1]
grid:
  success_bonus: [0.0, 1000.0]
  w_velocity: [0.0, 1.0]
  learning_rate: [1.0e-4, 3.0e-4]
random:
  num_samples: 1
  seed: 0
  space:
    randomize_E: {uniform: [0.0, 0.2]}
    randomize_friction: {uniform: [0.0, 0.4]}
metric: eval/episode_success
mode: max
max_batch: 16
