#!/usr/bin/env bash
# Table II on 2 CPU cores: one training of calvin_cpu on the scripted six-task store.
# usage: train.sh VARIANT SEED   (resumable: rerun it)
set -uo pipefail
variant=$1 seed=$2
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PATCHALIGN_CACHE=$HOME/.cache/patchalign
cd /work/runs/calvin_t2
out=runs/${variant}_s$seed
extra=()
case $variant in baseline*) extra+=(--set model.fusion=baseline) ;; esac
# *_next12: calvin_cpu's former target, the next 12 measured poses at the demonstration's pace
case $variant in *_next12) extra+=(--set data.trajectory_to_keyframe=false --set model.horizon=12) ;; esac
resume=()
[ -d "$out/checkpoints" ] && resume=(--resume "$out")
echo "start $(date -u +%FT%TZ) rev $(git -C /work/main rev-parse --short HEAD) $(git -C /work/main status --porcelain src | wc -l) changed"
/work/main/.venv/bin/patchalign train --preset calvin_cpu --data /work/runs/calvin_store_six \
    --out $out --set seed=$seed "${extra[@]}" "${resume[@]}"
echo "end $(date -u +%FT%TZ) rc $?"
