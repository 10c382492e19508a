#!/usr/bin/env bash
# Runs its jobs one after another: "train VARIANT SEED" or "eval RUN STEP"; a job whose
# output is complete returns at once, so a lane can be rerun after an interruption.
# usage: lane.sh NAME JOB... (each job one quoted argument)
set -uo pipefail
cd /work/runs/calvin_t2
name=$1; shift
for job in "$@"; do
  set -- $job
  case $1 in
    wait) while pgrep -f "train.sh $2 $3" >/dev/null; do sleep 20; done ;;
    train) ./train.sh $2 $3 >> logs/${2}_s$3.log 2>&1 ;;
    eval) ./eval.sh $2 $3 >> logs/eval_${2}_$3.log 2>&1 ;;
  esac
  echo "$name: $job done $(date -u +%FT%TZ)"
done
