#!/bin/bash
# Lead's Fig. 3 completion queue (issue 12 item 2), code pinned at the /work/runs worktree.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs/src
cd /work/runs
R=/work/main/results
P="/work/main/.venv/bin/python benchmarks/paper_fig3.py --exact-subset 1000 --resume"
git -C /work/runs rev-parse HEAD > $R/lead_queue_commit.txt
for dof in 3 4 5 6; do
  $P --datasets sarcos-real sarcos-sl --dofs $dof --methods lgp rfrls --out $R/fig3-sarcos-baselines
done
for dof in 2 3 4 5 6; do
  for ds in barrett-real barrett-sl; do
    $P --datasets $ds --dofs $dof --methods exact lgp rfrls --out $R/fig3-$ds-baselines
  done
done
for dof in 0 1 2 3 4 5 6; do
  for meth in dtc-random dtc-me; do
    $P --datasets barrett-real barrett-sl --dofs $dof --methods $meth --m 1000 \
       --batch-size 32 --m-step-max-samples 5000 --out $R/fig3-barrett-dtc
  done
done
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real barrett-sl sarcos-real sarcos-sl --dofs $dof --methods nusvr \
     --svr-cv-samples 1000 --svr-max-train 4000 --out $R/fig3-nusvr
done
echo "lead queue done"
