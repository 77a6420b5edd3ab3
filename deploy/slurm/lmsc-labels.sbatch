#!/usr/bin/env bash
# SemanticKITTI's SSC ground truth (voxels/*.bin, .label, .invalid, .occluded) for labelled sequences
# as a Slurm job array: each task builds its shard of every sequence's frames (the trainer reads
# SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT itself). Frames are independent; reruns rebuild a
# shard's frames and every file is written atomically.
#
#   SEQUENCES="00 01 02" sbatch --array=0-31 deploy/slurm/lmsc-labels.sbatch
#SBATCH --job-name=lmsc-labels
#SBATCH --cpus-per-task=4
#SBATCH --mem=8G
#SBATCH --time=12:00:00
set -euo pipefail
: "${LMSC_BIN:=/shared/lmsc/bin}"              # trainer (links libtorch: LD_LIBRARY_PATH to it)
: "${DATA:=/shared/semantickitti}"             # ROOT/sequences/NN/{velodyne,labels,poses.txt,calib.txt}
: "${SEQUENCES:=00 01 02 03 04 05 06 07 09 10}"
for seq in $SEQUENCES; do
  "$LMSC_BIN/trainer" ssc-labels --sequence "$DATA/sequences/$seq" --threads "${SLURM_CPUS_PER_TASK:-4}"
done
