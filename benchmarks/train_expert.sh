#!/usr/bin/env bash
# Train (or resume) a plain-SAC expert for one task with this project's policy (reward from the env).
# usage: benchmarks/train_expert.sh TASK DATASET_ROOT OUTPUT_DIR [STEPS]
# DATASET_ROOT: any LeRobotDataset of TASK (only its features are used: plain SAC reads no demos, observations stay raw).
set -euo pipefail
task=$1 root=$2 out=$3 steps=${4:-1000000}
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
if [ -e "$out/checkpoints/last/pretrained_model/train_config.json" ]; then
  exec lerobot-train --config_path="$out/checkpoints/last/pretrained_model/train_config.json" --resume=true
fi
exec lerobot-train \
  --policy.type=sd2ail --policy.reward_source=env --policy.push_to_hub=false --policy.device=cpu \
  --policy.sac_betas='[0.9,0.999]' --policy.actor_mean_reg=0 --policy.actor_log_std_reg=0 \
  --policy.normalize_observations=false --policy.warmup_steps=10000 --policy.log_freq=5000 \
  --dataset.repo_id="local/$(basename "$root")" --dataset.root="$root" \
  --env.type=mujoco --env.task="$task" --env.render_every=0 \
  --steps="$steps" --batch_size=1 --num_workers=0 --seed=1 \
  --eval_freq=25000 --eval.n_episodes=5 --eval.batch_size=5 --save_freq=50000 --log_freq=5000 \
  --output_dir="$out"
