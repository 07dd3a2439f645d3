#!/usr/bin/env bash
# 7-Scenes: train a map and localise every scene, for users who have the data.
#   bash experiments/run_7scenes.sh /data/7scenes [ref_step] [query_step] [features] [weights]
# Writes runs/7scenes/<scene>/{map,eval} and experiments/results/7scenes.md.
set -euo pipefail
ROOT=${1:?usage: run_7scenes.sh DATA_DIR [ref_step=10] [query_step=10] [features=sift] [weights]}
REF=${2:-10}; QRY=${3:-10}; FEAT=${4:-sift}; W=${5:-}
WARGS=(); [ -n "$W" ] && WARGS=(--weights "$W")
OUT=experiments/results/7scenes.md
echo "| scene | PnP median (cm / deg) | refined median (cm / deg) | recall 5cm/5deg | s / query |" > "$OUT.tmp"
echo "|---|---|---|---|---|" >> "$OUT.tmp"
for S in chess fire heads office pumpkin redkitchen stairs; do
  [ -d "$ROOT/$S" ] || { echo "skip $S (not in $ROOT)"; continue; }
  python -m jaxloc.train --dataset 7scenes --data-dir "$ROOT" --scene "$S" --ref-step "$REF" \
      --features "$FEAT" "${WARGS[@]}" --out "runs/7scenes/$S/map"
  python -m jaxloc.eval --dataset 7scenes --data-dir "$ROOT" --scene "$S" --ref-step "$REF" \
      --query-step "$QRY" --features "$FEAT" "${WARGS[@]}" --map "runs/7scenes/$S/map" --out "runs/7scenes/$S/eval"
  python - "$S" "runs/7scenes/$S/eval/results.json" >> "$OUT.tmp" <<'PY'
import json, sys
r = json.load(open(sys.argv[2]))
f = lambda v, s: "fail" if v is None else f"{v * s:.2f}"
print(f"| {sys.argv[1]} | {f(r['pnp_median_t_m'], 100)} / {f(r['pnp_median_r_deg'], 1)} | "
      f"{f(r['median_t_m'], 100)} / {f(r['median_r_deg'], 1)} | {r['recall_5cm_5deg'] * 100:.1f} % | {r['s_per_query']:.3f} |")
PY
done
{ echo "# 7-Scenes"; echo; cat "$OUT.tmp"; echo; echo "Produced by \`bash experiments/run_7scenes.sh $*\` on $(uname -m), $(nproc) cores, $(date -u +%F)."; } > "$OUT"
rm "$OUT.tmp"; cat "$OUT"
