#!/usr/bin/env bash
# The same short run through BenchMARL's maddpg_ace and through `ace-torchrl train`, in the
# low-end venv (BenchMARL 1.5.2, torchrl 0.11): ACE-D on `ablation` scaled to 3,000 episodes
# (75,000 frames), 500 worlds, 2x64 ReLU MLPs, lr 0.01, gamma 0.95, tau 0.01, batch 1,024,
# a 1e6 buffer, no evaluation, 125 updates per team after each of the 6 collections (750 in
# all: `learning_starts=0` on ours, BenchMARL's off-policy loop trains after every collection).
# The two runs go side by side, one thread each, so they share the machine's conditions.
# Prints both runs' frames, updates, wall time, env steps/s and peak RSS.
# Usage: benchmarks/compare_benchmarl.sh   (after `make .venv-low/.installed`)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
PY=${PY:-$PWD/.venv-low/bin/python}
OUT=${OUT:-$(mktemp -d)}
cd "$OUT"
/usr/bin/time -v "$PY" -m ace_torchrl.integrations.benchmarl algorithm=maddpg_ace task=ace/ablation \
  task.episodes=3000 experiment.max_n_frames=75000 experiment.loggers=[] \
  "model.num_cells=[64,64]" "critic_model.num_cells=[64,64]" \
  model.activation_class=torch.nn.ReLU critic_model.activation_class=torch.nn.ReLU \
  experiment.lr=0.01 experiment.gamma=0.95 experiment.polyak_tau=0.01 \
  experiment.off_policy_n_envs_per_worker=500 experiment.off_policy_collected_frames_per_batch=12500 \
  experiment.off_policy_n_optimizer_steps=125 experiment.off_policy_train_batch_size=1024 \
  experiment.off_policy_memory_size=1000000 experiment.evaluation=false experiment.render=false \
  experiment.create_json=false experiment.checkpoint_at_end=false \
  experiment.sampling_device=cpu experiment.train_device=cpu > "$OUT/benchmarl.log" 2>&1 &
BENCHMARL=$!
/usr/bin/time -v "$PY" -m ace_torchrl.experiments.cli train --preset ablation --method ace-d \
  --episodes 3000 --no-progress --run-dir "$OUT/ours" eval_every=0 keep_checkpoints=false \
  --checkpoint-every 0 learning_starts=0 > "$OUT/ours.log" 2>&1 &
OURS=$!
wait "$BENCHMARL"
wait "$OURS"
grep -h "frames=" "$OUT/benchmarl.log"
grep -h "Elapsed\|Maximum resident" "$OUT/benchmarl.log" "$OUT/ours.log"
"$PY" - "$OUT/ours/summary.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"ours: frames={s['env_steps']} updates={s['updates']} seconds={s['wall_s']:.1f} "
      f"env_steps_per_s={s['env_steps'] / s['wall_s']:.0f}")
EOF
