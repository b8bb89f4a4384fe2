#!/bin/bash
# Queue for the session after session 9 ($1 = a or b), one worker per core. Start with
#   rm -rf results/s8/*.claim; bash results/run_s10.sh a & bash results/run_s10.sh b &
# (a killed worker keeps its mkdir claims). Every PR2 step runs on /work/runs9, a worktree at
# ccf5038: the package that joints 2-5 were started with in session 9, so their evaluation
# logs (code digest 41a94a08) resume. PYTHONPATH names runs9's src/ first: greedygp must not
# come from the editable install of /work/main (run_s8.sh's mistake, docs/robot.md).
#   a: joints 2 4, b: joints 3 5 (finished joints are read back, not refitted); then
#   run_s9.sh (copy: docs/results/queue-s9.sh) does the rest: joint 6 for the first worker
#   done, the final PR2 run, then the Fig. 2 grid on /work/runs8/src.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1; R=/work/main/results; PY=/work/main/.venv/bin/python
cd /work/runs9
if [ "$W" = a ]; then J="2 4"; else J="3 5"; fi
PYTHONPATH=/work/runs9/src:/work/runs9 $PY -m examples.pr2.run --blas-threads 1 \
  --train-on measured --no-progress --out $R/pr2-paper-every-row --fit-joints $J \
  >> $R/s8/pr2-every-row-$W.log 2>&1
echo "$(date -u +%FT%TZ) worker $W: PR2 joints $J (code /work/runs9) rc $?" >> $R/s8/notes.txt
exec bash $R/run_s9.sh "$W"
