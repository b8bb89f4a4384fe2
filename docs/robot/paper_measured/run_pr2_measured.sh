#!/bin/bash
# Issue 15: PR2 paper scale on the measured signals (M-steps on 50,000 rows, as the truth run), code pinned at /work/runs2
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs2/src
cd /work/runs2
git rev-parse HEAD > /work/main/results/pr2-paper-measured.commit
/work/main/.venv/bin/python -m examples.pr2.run --train-on measured --optimize-max-samples 50000 \
   --blas-threads 1 --no-progress --out /work/main/results/pr2-paper-measured
echo "pr2 done rc=$?"
