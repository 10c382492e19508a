#!/usr/bin/env bash
# The calvin_cpu ceiling of the paper's six tasks (25 trials per task from CALVIN's sequences, seed 0), then the calvin preset's.
set -uo pipefail
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PATCHALIGN_CACHE=$HOME/.cache/patchalign PYTHONPATH=/work/main/src
cd /work/runs
echo "start $(date -u +%FT%TZ) rev $(git -C /work/main rev-parse --short HEAD)"
/usr/bin/time -v /work/venv-calvin/bin/python -m patchalign eval --benchmark calvin --oracle --preset calvin_cpu \
    --dataset-dir /work/runs/calvin_split_D \
    --episodes 25 --out /work/runs/calvin_ceiling/calvin_cpu
echo "end $(date -u +%FT%TZ) rc $?"
/usr/bin/time -v /work/venv-calvin/bin/python -m patchalign eval --benchmark calvin --oracle --preset calvin \
    --dataset-dir /work/runs/calvin_split_D --episodes 25 --out /work/runs/calvin_ceiling/calvin
echo "end calvin $(date -u +%FT%TZ) rc $?"
