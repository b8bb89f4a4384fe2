#!/bin/bash
# Queue for the session after session 10 ($1 = p, a or b; copy: docs/results/queue-s11.sh).
# Start all three with
#   rm -rf results/s8/*.claim
#   for w in p a b; do (nohup setsid bash results/run_s11.sh $w >/dev/null 2>&1 &); sleep 2; done
# 1. PR2 every row (code /work/runs9 = ccf5038, whose logs resume): each worker claims the
#    next joint without a .ggp (mkdir claim), in the order p, a, b; a worker that fitted a
#    joint, and p, then wait for all 7 and the first of them runs the rest of the experiment
#    (tracking, pushes, tables: the "final run"); a and b with nothing to fit go to step 2 at
#    nice 19, so a PR2 joint keeps its core.
# 2. The Fig. 2 grid (code /work/runs8/src = 8cd4a86, whose logs resume), a and b.
# 3. Fig. 3 FITC at the paper's size (m = 2000, 650 steps, every row): a on real SARCOS,
#    b on SL, code /work/runs10 (a worktree pinned at the end of session 10).
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python; OUT=$R/pr2-paper-every-row
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
J=(r_shoulder_pan_joint r_shoulder_lift_joint r_upper_arm_roll_joint r_elbow_flex_joint
   r_forearm_roll_joint r_wrist_flex_joint r_wrist_roll_joint)
run_pr2() {
  (cd /work/runs9 && PYTHONPATH=/work/runs9/src:/work/runs9 $PY -m examples.pr2.run \
     --blas-threads 1 --train-on measured --no-progress --out $OUT "$@")
}
n_joints() { ls $OUT/joints/*.ggp 2>/dev/null | wc -l; }
fitted=0
if [ ! -f $OUT/summary.json ]; then
  for j in 0 1 2 3 4 5 6; do
    if [ ! -f $OUT/joints/${J[$j]}.ggp ] && mkdir $R/s8/pr2-joint$j.claim 2>/dev/null; then
      log "PR2 joint $j (code /work/runs9)"
      run_pr2 --fit-joints $j >> $R/s8/pr2-every-row-$W.log 2>&1
      log "PR2 joint $j rc $?"; fitted=1
    fi
  done
  if [ "$fitted" = 1 ] || [ "$W" = p ]; then
    while [ "$(n_joints)" != 7 ] && pgrep -f "examples.pr2.run.*fit-joints" >/dev/null; do
      sleep 60
    done
    if [ "$(n_joints)" = 7 ] && mkdir $R/s8/pr2-final.claim 2>/dev/null; then
      log "all 7 joints: the rest of the PR2 experiment (code /work/runs9)"
      run_pr2 >> $R/s8/pr2-final.log 2>&1
      log "PR2 final run rc $?"
    fi
  fi
fi
[ "$W" = p ] && exit 0
log "Fig. 2 grid (code /work/runs8/src, nice 19)"
# nice alone does not reach across autogroups (each setsid worker is one): lower this
# worker's whole autogroup, so the PR2 processes in the other groups keep their cores
echo 19 > /proc/self/autogroup 2>/dev/null
(cd /work/runs8 && PYTHONPATH=/work/runs8/src nice -n 19 $PY benchmarks/paper_fig2.py --paper \
   --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1)
rc=$?; log "Fig. 2 rc $rc"
[ "$rc" = 0 ] || exit $rc
if [ "$W" = a ]; then D=real; else D=sl; fi
log "Fig. 3 FITC, paper size, $D (code /work/runs10)"
(cd /work/runs10 && PYTHONPATH=/work/runs10/src $PY benchmarks/paper_fig3.py --paper \
   --methods fitc --datasets $D --resume --out $R/fig3-fitc-paper-$D >> $R/s8/fig3-fitc-$D.log 2>&1)
log "Fig. 3 FITC $D rc $?"
