#!/usr/bin/env bash
# usage: SEED=s SRC=tree/src train_eval.sh variant   (train 6000 steps on store_mw5, then evaluate 10 eps x seeds 0,1,2)
set -eu
v=$1; s=${SEED:-0}
cd /work/runs
export PYTHONPATH=${SRC:?set SRC to a source tree (the runs used ee6041b, bb3b112 and a747f2d)} MUJOCO_GL=egl OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
PA=/work/main/.venv/bin/patchalign
echo "start train $v s$s $(date -u +%FT%T)"
$PA train --preset metaworld_cpu --data store_mw5 --out mw5L_${v}_s$s --max-steps 6000 \
  --set model.fusion=$v --set num_threads=1 --set seed=$s --set feature_cache=auto --set progress=false \
  --set checkpoint_every=500 --set val_every=500 --set precision=fp32
echo "start eval $v s$s $(date -u +%FT%T)"
$PA eval --checkpoint mw5L_${v}_s$s --tasks coffee-pull-v3,coffee-push-v3,push-wall-v3,soccer-v3,sweep-into-v3 \
  --episodes 10 --seeds 0,1,2 --max-steps 300 --precision fp32 --out final_mw5L_${v}_s$s
echo "done $v s$s $(date -u +%FT%T)"
