# 8 configurations of TripodLeg in one compiled group: 2 learning rates × 2 entropy costs
# × 2 seeds (python -m tripod.sweep experiments/sweeps/leg_lr_entropy.yaml, ≈ 1 min on 2 cores)
name: leg-lr-entropy
env: TripodLeg
preset: smoke
ppo:
  num_timesteps: 20000
  num_evals: 4
seeds: [0, 1]
grid:
  learning_rate: [3.0e-4, 1.0e-3]
  entropy_cost: [1.0e-3, 1.0e-2]
metric: eval/episode_reward
mode: max
