#!/bin/bash
# Queue from session 11 on ($1 = a or b; copy: docs/results/queue-s12.sh). Start both with
#   for w in a b; do (nohup setsid bash results/run_s12.sh $w >/dev/null 2>&1 &); sleep 2; done
# 1. The Fig. 2 grid (code /work/runs8/src = 8cd4a86, whose logs resume): both workers claim
#    fits one at a time (flock in results/fig2-paper/claims/).
# 2. Fig. 3 FITC at the paper's size (m = 2000, 650 steps, every row), one DoF after another,
#    each resumable per evaluation: a on real SARCOS then real Barrett, b on SL SARCOS then
#    SL Barrett, code /work/runs10 (a worktree pinned at 912e454, end of session 10).
# Both steps run with the worker's autogroup at nice 19, so interactive work keeps its core.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
# nice alone does not reach across autogroups (each setsid worker is one)
echo 19 > /proc/self/autogroup 2>/dev/null
log "Fig. 2 grid (code /work/runs8/src, autogroup nice 19)"
(cd /work/runs8 && PYTHONPATH=/work/runs8/src nice -n 19 $PY benchmarks/paper_fig2.py --paper \
   --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1)
rc=$?; log "Fig. 2 rc $rc"
[ "$rc" = 0 ] || exit $rc
if [ "$W" = a ]; then SETS="real barrett-real"; else SETS="sl barrett-sl"; fi
for D in $SETS; do
  log "Fig. 3 FITC, paper size, $D (code /work/runs10)"
  (cd /work/runs10 && PYTHONPATH=/work/runs10/src nice -n 19 $PY benchmarks/paper_fig3.py --paper \
     --methods fitc --datasets $D --resume --out $R/fig3-fitc-paper-$D >> $R/s8/fig3-fitc-$D.log 2>&1)
  rc=$?; log "Fig. 3 FITC $D rc $rc"
  [ "$rc" = 0 ] || exit $rc
done
