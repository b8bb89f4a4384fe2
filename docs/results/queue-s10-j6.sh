#!/bin/bash
# Session 10: PR2 joint 6 as a third process beside workers a and b (joints 4, 5), so that the
# arm's 7 joints finish about 1 h sooner than one after another; same code as joints 2-5
# (/work/runs9 = ccf5038, digest 41a94a08). Then the final PR2 run once 7 .ggp exist.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
R=/work/main/results; PY=/work/main/.venv/bin/python
cd /work/runs9
log() { echo "$(date -u +%FT%TZ) worker j6: $*" >> $R/s8/notes.txt; }
O="--blas-threads 1 --train-on measured --no-progress --out $R/pr2-paper-every-row"
run_pr2() { PYTHONPATH=/work/runs9/src:/work/runs9 $PY -m examples.pr2.run $O "$@"; }
if mkdir $R/s8/pr2-joint6.claim 2>/dev/null; then
  run_pr2 --fit-joints 6 >> $R/s8/pr2-every-row-j6.log 2>&1; log "PR2 joint 6 (code /work/runs9) rc $?"
fi
while [ "$(ls $R/pr2-paper-every-row/joints/*.ggp 2>/dev/null | wc -l)" != 7 ] && pgrep -f "fit-joints" >/dev/null; do sleep 60; done
n=$(ls $R/pr2-paper-every-row/joints/*.ggp 2>/dev/null | wc -l)
if [ "$n" = 7 ] && mkdir $R/s8/pr2-final.claim 2>/dev/null; then
  log "all 7 joints, running the rest of the PR2 experiment (code /work/runs9)"
  run_pr2 >> $R/s8/pr2-final.log 2>&1
  log "PR2 final run rc $?"
fi
