#!/usr/bin/env bash
# One-shot training of the bundled weights for a fixed number of minutes, from the committed
# weights (recipes/weights), on whatever device is there (a GPU if torch sees one):
#
#   bash benchmarks/train_oneshot.sh OUT MINUTES [--set key=value ...]
#
# writes OUT/run (the run folder: metrics.jsonl, TensorBoard, checkpoints, best.safetensors),
# then OUT/regformer_pp_kitti_sim.safetensors and its JSON card (the best validated model of
# the run, scored on the held-out simulator drives and reported on the real KITTI frames).
# The schedules continue from the step the committed weights had reached (schedule.start: null).
# CONFIG picks another training config (default configs/regformer_pp_kitti_sim.yaml), e.g. the
# refiner stage: CONFIG=configs/regformer_pp_kitti_refiner.yaml bash benchmarks/train_oneshot.sh OUT 60
# Rehearse it on a CPU with a few minutes and a small evaluation:
#   EVAL_ARGS="--seeds 1000 --frames 14" bash benchmarks/train_oneshot.sh runs/oneshot 3 --set validation.pairs_per_seed=1
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: train_oneshot.sh OUT MINUTES [--set key=value ...]}
MINUTES=${2:?usage: train_oneshot.sh OUT MINUTES [--set key=value ...]}
shift 2
CONFIG=${CONFIG:-configs/regformer_pp_kitti_sim.yaml}
mkdir -p "$OUT"
cp recipes/weights/regformer_pp_kitti_sim.safetensors "$OUT/init.safetensors"
extra=()
if python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  # a GPU: bigger batches (the paper's 16), the CPU cores simulate
  extra=(--set data.batch_size=16 --set data.num_workers=8 --set runtime.amp=bf16)
fi
start=$(date +%s)
python -m lidarreg train "$CONFIG" --out "$OUT/run" --max-minutes "$MINUTES" --no-progress \
  --set model.init="$OUT/init.safetensors" --set data.simulator.cache_dir="$OUT/cache" \
  --set checkpoint.export=model.safetensors "${extra[@]}" "$@"
hours=$(python -c "print(round(($(date +%s) - $start) / 3600, 3))")
best="$OUT/run/best.safetensors"
[ -f "$best" ] || best="$OUT/run/model.safetensors"
# shellcheck disable=SC2086
python benchmarks/evaluate_bundled.py "$best" --out-dir "$OUT" --run "$OUT/run" --hours "$hours" --output-level auto ${EVAL_ARGS:-} \
  --command "CONFIG=$CONFIG bash benchmarks/train_oneshot.sh OUT $MINUTES $*" --budget "$MINUTES minutes from the committed weights"
