# Raw-action PPO (preset raw): which reward and exploration choices move success, vmapped in one
# compiled group (8 configurations × 2 seeds × 64 envs = 1,024 robots per step). Sized for a
# GPU (python -m tripod.sweep experiments/sweeps/raw_ablation.yaml); on the 2-core CPU one
# raw run of 500k actions alone takes ≈ 60 min, so this sweep would take most of a day there.
name: raw-ablation
env: TripodWalk
preset: raw
env_config: {}
ppo: {num_timesteps: 3000000, num_envs: 64, batch_size: 16, num_minibatches: 4, num_evals: 10,
      num_eval_envs: 32}
seeds: [0, 1]
grid:
  w_progress: [0.0, 1.0]
  success_bonus: [0.0, 1000.0]
  entropy_cost: [1.0e-3, 1.0e-2]
metric: eval/episode_success
mode: max
max_batch: 16
