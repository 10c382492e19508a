#!/usr/bin/env bash
# The ceiling of calvin_cpu with the keyframe target (run at f1a6b1f, where the two --set overrides
# gave it; from the commit that made it calvin_cpu's target on, `--preset calvin_cpu` alone is the same).
set -uo pipefail
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PATCHALIGN_CACHE=$HOME/.cache/patchalign PYTHONPATH=/work/main/src
cd /work/runs
echo "start $(date -u +%FT%TZ) rev $(git -C /work/main rev-parse --short HEAD)"
/usr/bin/time -v /work/venv-calvin/bin/python -m patchalign eval --benchmark calvin --oracle --preset calvin_cpu \
    --set data.trajectory_to_keyframe=true --set model.horizon=20 \
    --dataset-dir /work/runs/calvin_split_D --episodes 25 --out /work/runs/calvin_t2/ceiling_calvin_cpu_keyframe
echo "end $(date -u +%FT%TZ) rc $?"
