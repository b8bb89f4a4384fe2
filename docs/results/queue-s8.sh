#!/bin/bash
# Session 8 queue, one worker per core ($1 = a or b; $2 = optional PID to wait for first: the
# worker's PR2 process already running). Code: /work/runs8 (src/greedygp is 8cd4a86's, so every
# checkpoint resumes; later commits there change benchmarks/, docs/ and tests/ only).
# One BLAS thread per worker.
#   a: PR2 every-row joints 0 2 4, b: joints 1 3 5 (examples.pr2.run --fit-joints); the first
#   worker done with its three takes joint 6 (mkdir claim); whichever worker then finds all
#   seven joint models runs the rest of the PR2 experiment (mkdir claim); then both work
#   through the Fig. 2 grid together (paper_fig2.py --paper claims each fit by flock).
# A killed worker leaves its mkdir claim: remove results/s8/*.claim before rerunning.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python
cd /work/runs8
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
if [ -n "$2" ]; then while kill -0 "$2" 2>/dev/null; do sleep 30; done; fi
O="--blas-threads 1 --train-on measured --no-progress --out $R/pr2-paper-every-row"
pr2() { PYTHONPATH=/work/runs8 $PY -m examples.pr2.run $O "$@" >> $R/s8/pr2-every-row-$W.log 2>&1; }
if [ "$W" = a ]; then J="0 2 4"; else J="1 3 5"; fi
pr2 --fit-joints $J; log "PR2 joints $J rc $?"
if mkdir $R/s8/pr2-joint6.claim 2>/dev/null; then pr2 --fit-joints 6; log "PR2 joint 6 rc $?"; fi
n=$(ls $R/pr2-paper-every-row/joints/*.ggp 2>/dev/null | wc -l)
if [ "$n" = 7 ] && mkdir $R/s8/pr2-final.claim 2>/dev/null; then
  log "all 7 joints, running the rest of the PR2 experiment"
  PYTHONPATH=/work/runs8 $PY -m examples.pr2.run $O >> $R/s8/pr2-final.log 2>&1
  log "PR2 final run rc $?"
fi
log "Fig. 2 grid"
PYTHONPATH=/work/runs8/src $PY benchmarks/paper_fig2.py --paper --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1
log "Fig. 2 rc $?"
