#!/usr/bin/env bash
# The paper's CALVIN protocol (6 tasks x 25 trials, stack_block after a lift, 360 steps per subtask)
# for one checkpoint.  usage: eval.sh RUN STEP   (skips a finished report; rerun to resume)
set -uo pipefail
run=$1 step=$2
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PATCHALIGN_CACHE=$HOME/.cache/patchalign MUJOCO_GL=egl
cd /work/runs/calvin_t2
out=eval/$run/$(printf %08d $step)
[ -f $out/results.json ] && { echo "done $out"; exit 0; }
echo "start $(date -u +%FT%TZ) rev $(git -C /work/main rev-parse --short HEAD) load $(cut -d' ' -f1-3 /proc/loadavg)"
/usr/bin/time -v /work/venv-calvin/bin/python -m patchalign eval --benchmark calvin --checkpoint runs/$run/checkpoints/$(printf %08d $step) \
    --dataset-dir /work/runs/calvin_split_D --episodes 25 --out $out
echo "end $(date -u +%FT%TZ) rc $? load $(cut -d' ' -f1-3 /proc/loadavg)"
