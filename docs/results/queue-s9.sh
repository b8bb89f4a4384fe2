#!/bin/bash
# Session 9 queue, replacing run_s8.sh for what is left ($1 = a or b; $2 = PID of the worker's
# running PR2 process, which keeps running: it fits joints 0 2 4 (a) or 1 3 5 (b) with the
# package code it imported at 00:07 UTC, /work/main/src at ccf5038).
# run_s8.sh put /work/runs8 (not /work/runs8/src) on PYTHONPATH for the PR2 run, so the PR2
# processes imported greedygp from the editable install, /work/main/src, as it was when each
# started. Here the rest of the PR2 experiment (joint 6, then the final run) uses /work/runs9,
# a worktree at ccf5038, the code of joints 2-5; the Fig. 2 grid keeps /work/runs8/src
# (8cd4a86's package: its checkpoints resume).
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python
cd /work/runs9
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
if [ -n "$2" ]; then while kill -0 "$2" 2>/dev/null; do sleep 30; done; fi
log "PR2 process $2 ended"
O="--blas-threads 1 --train-on measured --no-progress --out $R/pr2-paper-every-row"
run_pr2() { PYTHONPATH=/work/runs9/src:/work/runs9 $PY -m examples.pr2.run $O "$@"; }
if mkdir $R/s8/pr2-joint6.claim 2>/dev/null; then
  run_pr2 --fit-joints 6 >> $R/s8/pr2-every-row-$W.log 2>&1; log "PR2 joint 6 (code /work/runs9) rc $?"
fi
n=$(ls $R/pr2-paper-every-row/joints/*.ggp 2>/dev/null | wc -l)
if [ "$n" = 7 ] && mkdir $R/s8/pr2-final.claim 2>/dev/null; then
  log "all 7 joints, running the rest of the PR2 experiment (code /work/runs9)"
  run_pr2 >> $R/s8/pr2-final.log 2>&1
  log "PR2 final run rc $?"
fi
# session 10: nice 19, so the PR2 joint still running (joint 6, results/run_s10_j6.sh) keeps a core
log "Fig. 2 grid (code /work/runs8/src, nice 19)"
cd /work/runs8
PYTHONPATH=/work/runs8/src nice -n 19 $PY benchmarks/paper_fig2.py --paper --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1
log "Fig. 2 rc $?"
