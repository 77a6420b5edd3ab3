#!/usr/bin/env bash
# Semantic scene completion over a whole SemanticKITTI tree as a Slurm job array: each array task
# completes the frames of its shard (lmsc-runtime reads SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT
# itself), and all tasks write one prediction tree. A task that dies is rerun by resubmitting its
# index (`sbatch --array=7 ...`): finished frames are skipped, half-written files never exist.
#
#   sbatch --array=0-15 deploy/slurm/lmsc-infer.sbatch
#
# The release binaries and libonnxruntime.so live on a shared volume; set the paths below or export
# them before sbatch. No libtorch is needed.
#SBATCH --job-name=lmsc-infer
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
set -euo pipefail
: "${LMSC_BIN:=/shared/lmsc/bin}"              # lmsc-runtime
: "${ORT_DYLIB_PATH:=/shared/lmsc/lib/libonnxruntime.so}"
: "${MODELS:=/shared/lmsc/models}"             # lmsc_1_*.onnx + manifest.json
: "${DATA:=/shared/semantickitti}"             # ROOT/sequences/NN/{voxels,velodyne}/
: "${OUT:=/shared/lmsc/predictions}"           # ROOT/sequences/NN/predictions/
: "${SCALE:=1_1}"
export ORT_DYLIB_PATH
exec "$LMSC_BIN/lmsc-runtime" --models "$MODELS" --scale "$SCALE" --input "$DATA" --out "$OUT" \
  --threads "${SLURM_CPUS_PER_TASK:-2}" --quiet
