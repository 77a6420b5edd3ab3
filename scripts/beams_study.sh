#!/usr/bin/env bash
# Issue 42's study, the LMSCNet paper's fewer-layer ablation on real scans: the shared SemanticKITTI
# scans cut to 64/32/16/8 layers (every 1st/2nd/4th/8th ring, rings from the scan order,
# `lmsc-runtime voxelize --layers`), completed by a model at every scale and scored against the
# unchanged ground truth (`lmsc-runtime eval`).
#
#   bash scripts/beams_study.sh [OUT]     (default OUT: runs/beams; MODELS=DIR, default models/)
#
# Frames: scans 0 and 5 of the ten shared sequences (00-07, 09, 10; never 08), ground truth built the
# SemanticKITTI way from the scans after them (future scans only, `ssc_labels`, the job's eval/
# frames). The shipped models/ trained on every scan of these sequences, so for it the figures are
# not held out. Writes OUT/beams.md (the table) and OUT/beams.json; ~7 min on a loaded 2-core host
# after the build.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="$(mkdir -p "${1:-runs/beams}" && cd "${1:-runs/beams}" && pwd)"
models="${MODELS:-models}"
mini="${LMSC_SHARED:-$root/../shared}/data/semantickitti-mini"
[ -f "$mini/unpack.sh" ] || { echo "beams_study: $mini/unpack.sh is missing (the shared SemanticKITTI frames)" >&2; exit 1; }

cargo build --release -q -p lmsc-cli
cargo build --release -q -p lmsc-datagen --example ssc_labels
rel="$(bash scripts/target_dir.sh release)"
bin="$rel/lmsc-runtime"
ssc="$rel/examples/ssc_labels"

bash "$mini/unpack.sh" "$out/source" >/dev/null
seqs=$(cd "$out/source/sequences" && ls -d [0-9][0-9] | grep -vx 08)
for s in $seqs; do
  t="$out/truth/sequences/$s/voxels"
  [ -f "$t/.complete" ] && continue
  "$ssc" --sequence "$out/source/sequences/$s" --out "$t" >/dev/null
  touch "$t/.complete"
done

scales="1_1 1_2 1_4 1_8"
json="$out/beams.json"
echo "[" >"$json"
first=1
for layers in 64 32 16 8; do
  tree="$out/layers_$layers"
  occupied=0
  frames=0
  for s in $seqs; do
    mkdir -p "$tree/sequences/$s/voxels"
    for label in "$out/truth/sequences/$s/voxels/"*.label; do
      f="$(basename "$label" .label)"
      src="$out/source/sequences/$s"
      line=$("$bin" voxelize --input "$src/velodyne/$f.bin" --labels "$src/labels/$f.label" \
        --layers "$layers" --out "$tree/sequences/$s/voxels/$f.bin" | grep '^wrote')
      if [ "$layers" = 64 ]; then
        # All 64 layers must give exactly the ground-truth tree's input grid.
        cmp -s "$tree/sequences/$s/voxels/$f.bin" "$out/truth/sequences/$s/voxels/$f.bin" ||
          { echo "beams_study: 64 layers of $s/$f differ from ssc_labels' input grid" >&2; exit 1; }
      fi
      n=$(printf '%s\n' "$line" | sed -n 's/.*: \([0-9]*\) occupied voxels.*/\1/p')
      occupied=$((occupied + n))
      frames=$((frames + 1))
    done
  done
  occ=$(awk -v o="$occupied" -v f="$frames" 'BEGIN { printf "%.3f", 100 * o / (f * 256 * 256 * 32) }')
  row="{\"layers\": $layers, \"frames\": $frames, \"input_occupied_pct\": $occ"
  for scale in $scales; do
    "$bin" --models "$models" --scale "$scale" --input "$tree" --out "$out/pred_$layers" --quiet --overwrite >/dev/null
    r=$("$bin" eval --data "$out/truth" --predictions "$out/pred_$layers" --sequences "$(echo $seqs | tr ' ' ,)" \
      --scale "$scale" --json)
    iou=$(printf '%s' "$r" | sed -n 's/.*"iou_completion":\([0-9.e-]*\).*/\1/p')
    miou=$(printf '%s' "$r" | sed -n 's/.*"miou":\([0-9.e-]*\).*/\1/p')
    row="$row, \"iou_$scale\": $iou, \"miou_$scale\": $miou"
  done
  [ $first = 1 ] || echo "," >>"$json"
  first=0
  printf '%s}' "$row" >>"$json"
  echo "beams_study: $layers layers done: $row}" >&2
done
echo "]" >>"$json"

{
  echo "Layers of the shared SemanticKITTI scans kept every k-th ring (rings from the scan order,"
  echo "\`lmsc-runtime voxelize --layers\`), ground truth unchanged; model \`$models\`; $frames frames"
  echo "(scans 0 and 5 of sequences $(echo $seqs | tr ' ' ,)), one confusion matrix over all of them."
  echo "IoU / mIoU %; \`bash scripts/beams_study.sh\`."
  echo
  echo "| layers | input occupied | 1:1 IoU / mIoU | 1:2 IoU / mIoU | 1:4 IoU / mIoU | 1:8 IoU / mIoU |"
  echo "|---|---|---|---|---|---|"
  "${LMSC_PYTHON:-python3}" - "$json" <<'PY'
import json, sys
for r in json.load(open(sys.argv[1])):
    cells = [f"{100 * r['iou_' + s]:.1f} / {100 * r['miou_' + s]:.1f}" for s in ("1_1", "1_2", "1_4", "1_8")]
    print(f"| {r['layers']} | {r['input_occupied_pct']:.2f}% | " + " | ".join(cells) + " |")
PY
} >"$out/beams.md"
cat "$out/beams.md"
