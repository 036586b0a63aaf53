#!/usr/bin/env bash
# One command that turns a GPU into a checkpoint, with the training recipe of
# docs/data-and-training.md ("Training"): the same commands, options and batches, on --device cuda.
#   deploy/train-gpu.sh DATA_DIR RUN_DIR [DYNAMICS_STEPS] [HELDOUT_DIR]
# DATA_DIR holds `lgbnd simulate` output (manifest.json + shards/); on a 16-core GPU machine
# `lgbnd simulate --split train --episodes 1200 --workers 16` rebuilds it (about 20 s of one
# core per episode). Runs are resumable: rerun the same command after an interruption (a resume
# may only grow DYNAMICS_STEPS; another recipe is refused).
set -euo pipefail
data=${1:?usage: deploy/train-gpu.sh DATA_DIR RUN_DIR [DYNAMICS_STEPS] [HELDOUT_DIR]}
run=${2:?usage: deploy/train-gpu.sh DATA_DIR RUN_DIR [DYNAMICS_STEPS] [HELDOUT_DIR]}
steps=${3:-20000}
heldout=${4:-}
device=${LGBND_TRAIN_DEVICE:-cuda}
lgbnd=${LGBND:-lgbnd}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi: device $device"
"$lgbnd" train roi --data "$data" --out "$run/roi" --steps 3000 --batch 8 --device "$device" --checkpoint-every 1000
"$lgbnd" train dynamics --data "$data" --out "$run/dyn" --steps "$steps" --batch 8 --device "$device" \
    --checkpoint-every 2000 --base "$run/roi/final" --region proposer --noise 5e-4 --pushforward 0.5 \
    --loss-weighting window --feature-floor 1e-3 --carry-prior
if [ -n "$heldout" ]; then
    "$lgbnd" eval --checkpoint "$run/dyn/final" --data "$heldout" --compare learned,geo:12 --horizon 10 \
        --max-windows 120 --stride 8 --episodes 120 --device "$device" --json "$run/eval.json"
fi
echo "checkpoint: $run/dyn/final"
