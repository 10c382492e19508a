#!/usr/bin/env bash
# usage: SEED=s SRC=tree/src train_eval.sh off|auto   (PatchAlign, region_cache off or auto: train 6000 steps on
# store_mw5, then evaluate 10 episodes x seeds 0,1,2 on the five tasks; as results/metaworld-medium5-table3-6000steps/train_eval.sh)
set -eu
rc=$1; s=${SEED:-0}
cd /work/runs
export PYTHONPATH=${SRC:?set SRC to a source tree} MUJOCO_GL=egl OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
PA=/work/main/.venv/bin/patchalign
out=mw5L_patchalign_rc${rc}_s$s
echo "start train region_cache=$rc s$s $(date -u +%FT%T)"
$PA train --preset metaworld_cpu --data store_mw5 --out $out --max-steps 6000 \
  --set model.fusion=patchalign --set num_threads=1 --set seed=$s --set feature_cache=auto --set progress=false \
  --set checkpoint_every=500 --set val_every=500 --set precision=fp32 --set region_cache=$rc
echo "start eval region_cache=$rc s$s $(date -u +%FT%T)"
$PA eval --checkpoint $out --tasks coffee-pull-v3,coffee-push-v3,push-wall-v3,soccer-v3,sweep-into-v3 \
  --episodes 10 --seeds 0,1,2 --max-steps 300 --precision fp32 --out final_$out
echo "done region_cache=$rc s$s $(date -u +%FT%T)"
