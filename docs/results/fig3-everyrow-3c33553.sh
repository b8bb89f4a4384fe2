#!/bin/bash
# Issue 11 item 7: Fig. 3 DTC+ME on every row (--paper: m=2000, 10 EM, B=1, M-steps on all rows), code pinned at /work/runs2
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs2/src
cd /work/runs2
git rev-parse HEAD > /work/main/results/fig3-everyrow.commit
for dof in 0 1 2 3 4 5 6; do
  /work/main/.venv/bin/python benchmarks/paper_fig3.py --paper --methods dtc-me --batch-size 1 \
     --datasets sarcos-real sarcos-sl --dofs $dof --resume --out /work/main/results/fig3-everyrow
done
echo "fig3 everyrow done"
