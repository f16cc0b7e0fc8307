#!/bin/bash
# Matched-budget raw-PPO ablation (issue #19): each factor of the raw preset changed alone,
# trained to the first checkpoint of the main run (100,352 actions), then evaluated on the
# study's 50 goals (seed 0, no path). Pinned to core 0. Needs the main run (runs/raw-main:
# python -m tripod.train --preset raw --name raw-main) and last round's w_progress=0 run
# (runs/raw-noprog: --preset raw --env-set w_progress=0 --ppo-set num_timesteps=100000
# num_evals=2 --no-eval --name raw-noprog).
cd "$(dirname "$0")/../../.."
T="taskset -c 0"
ev() { $T python -m tripod.eval "$1" --no-path --no-progress --out "$2" > "$2.log" 2>&1; }
ev runs/raw-main/checkpoints/000000100352 runs/abl-eval-main
ev runs/raw-noprog/checkpoints/000000100352 runs/abl-eval-noprog
run() { name=$1; shift
  $T python -m tripod.train --preset raw "$@" --no-eval --no-progress --name abl-$name > runs/abl-$name.log 2>&1
  ck=$(ls -d runs/abl-$name/checkpoints/* | tail -1)
  ev "$ck" runs/abl-eval-$name
  echo "$name done $(date)"
}
run nobonus --env-set success_bonus=0 --ppo-set num_timesteps=100000 num_evals=2
run noextras --env-set obs_velocity=false obs_goal_relative=false obs_prev_action=false --ppo-set num_timesteps=100000 num_evals=2
run ent1e-3 --ppo-set num_timesteps=100000 num_evals=2 entropy_cost=0.001
run everystep --env-set control_steps=1 --ppo-set num_timesteps=500000 num_evals=2 episode_length=1000
