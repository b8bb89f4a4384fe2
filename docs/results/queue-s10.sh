#!/bin/bash
# Queue for the session after session 9 ($1 = a or b), one worker per core. Start with
#   rm -rf results/s8/*.claim; bash results/run_s10.sh a & bash results/run_s10.sh b &
# (a killed worker keeps its mkdir claims). Every PR2 step runs on /work/runs9, a worktree at
# ccf5038: the package that joints 2-5 were started with in session 9, so their evaluation
# logs (code digest 41a94a08) resume. PYTHONPATH names runs9's src/ first: greedygp must not
# come from the editable install of /work/main (run_s8.sh's mistake, docs/robot.md).
#   a: joints 2 4, b: joints 3 5 (finished joints are read back, not refitted); the first
#   worker done takes joint 6; whoever then finds all seven joint models runs the rest of
#   the PR2 experiment; then both run the Fig. 2 grid on /work/runs8/src (8cd4a86's package).
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python
cd /work/runs9
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
O="--blas-threads 1 --train-on measured --no-progress --out $R/pr2-paper-every-row"
run_pr2() { PYTHONPATH=/work/runs9/src:/work/runs9 $PY -m examples.pr2.run $O "$@"; }
if [ "$W" = a ]; then J="2 4"; else J="3 5"; fi
run_pr2 --fit-joints $J >> $R/s8/pr2-every-row-$W.log 2>&1; log "PR2 joints $J (code /work/runs9) rc $?"
if mkdir $R/s8/pr2-joint6.claim 2>/dev/null; then
  run_pr2 --fit-joints 6 >> $R/s8/pr2-every-row-$W.log 2>&1; log "PR2 joint 6 (code /work/runs9) rc $?"
fi
n=$(ls $R/pr2-paper-every-row/joints/*.ggp 2>/dev/null | wc -l)
if [ "$n" = 7 ] && mkdir $R/s8/pr2-final.claim 2>/dev/null; then
  log "all 7 joints, running the rest of the PR2 experiment (code /work/runs9)"
  run_pr2 >> $R/s8/pr2-final.log 2>&1
  log "PR2 final run rc $?"
fi
log "Fig. 2 grid (code /work/runs8/src)"
cd /work/runs8
PYTHONPATH=/work/runs8/src $PY benchmarks/paper_fig2.py --paper --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1
log "Fig. 2 rc $?"
