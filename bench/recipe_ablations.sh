#!/usr/bin/env bash
# Leave-one-out ablations of the dynamics recipe (docs/data-and-training.md, "What each recipe option buys"):
# every variant trains STEPS GNN steps on the same proposer, data and seed, then is evaluated on
# the held-out windows and whole episodes next to the baselines. Resumable; 1 torch thread each.
#   bench/recipe_ablations.sh BASE_ROI_CHECKPOINT OUT_DIR [STEPS] [VARIANT ...]
# then: python bench/ablation_table.py OUT_DIR
set -euo pipefail
base=${1:?usage: bench/recipe_ablations.sh BASE_ROI_CHECKPOINT OUT_DIR [STEPS] [VARIANT ...]}
out=${2:?usage: bench/recipe_ablations.sh BASE_ROI_CHECKPOINT OUT_DIR [STEPS] [VARIANT ...]}
steps=${3:-2500}
shift $(( $# < 3 ? $# : 3 ))
lgbnd=${LGBND:-lgbnd}
common="--noise 5e-4 --feature-floor 1e-3"
declare -A variant=(
  [full]="$common --region proposer --pushforward 0.5 --loss-weighting window --carry-prior"
  [no_carry]="$common --region proposer --pushforward 0.5 --loss-weighting window --no-carry-prior"
  [no_pushforward]="$common --region proposer --pushforward 0 --loss-weighting window --carry-prior"
  [v0_recipe]="--region moving --noise 2e-4 --pushforward 0 --loss-weighting particle --feature-floor 1e-6 --no-carry-prior"
  [region_moving]="$common --region moving --pushforward 0.5 --loss-weighting window --carry-prior"
  [plain_features]="$common --region proposer --pushforward 0.5 --loss-weighting window --carry-prior --node-features none"
  [particle_weighting]="$common --region proposer --pushforward 0.5 --loss-weighting particle --carry-prior"
)
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(full no_carry no_pushforward v0_recipe region_moving plain_features particle_weighting)
mkdir -p "$out"
for name in "${names[@]}"; do
  [ -n "${variant[$name]:-}" ] || { echo "unknown variant $name" >&2; exit 2; }
  [ -f "$out/$name/eval.json" ] && continue
  OMP_NUM_THREADS=1 "$lgbnd" train dynamics --out "$out/$name" --steps "$steps" --batch 8 --checkpoint-every 500 \
      --base "$base" ${variant[$name]} > "$out/$name.train.log" 2>&1
  OMP_NUM_THREADS=1 "$lgbnd" eval --checkpoint "$out/$name/final" --horizon 10 --max-windows 120 --stride 8 \
      --episodes 40 --json "$out/$name/eval.json" > "$out/$name.eval.log" 2>&1
done
