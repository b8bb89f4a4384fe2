#!/bin/bash
# Session 7 queue: two workers ($1 = worker name) take jobs from the list below in order, each
# job claimed by mkdir of results/s7/claims/<job>; every job writes its own --out folder, so
# no two processes write one CSV. Code at /work/runs5 (8cd4a86), one BLAS thread per worker.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH=/work/runs5/src
cd /work/runs5
R=/work/main/results
PY=/work/main/.venv/bin/python
P="$PY benchmarks/paper_fig3.py --exact-subset 1000 --resume"
SVR="--methods nusvr --svr-cv-samples 1000 --svr-max-train 4000"
B32="--m 1000 --batch-size 32 --m-step-max-samples 5000"
mkdir -p $R/s7/claims
git rev-parse HEAD > $R/s7/commit
jobs=()
for d in 3 4 5 6; do jobs+=("nusvr-sarcos-sl-d$d|$P --datasets sarcos-sl --dofs $d $SVR --out $R/fig3-s7-nusvr-sarcos-sl-d$d"); done
for d in 4 5 6; do jobs+=("nusvr-barrett-sl-d$d|$P --datasets barrett-sl --dofs $d $SVR --out $R/fig3-s7-nusvr-barrett-sl-d$d"); done
for d in 0 1 2 3 4 5 6; do jobs+=("fitc-barrett-sl-d$d|$P --datasets barrett-sl --dofs $d --methods fitc --out $R/fig3-s7-barrett-fitc-sl-d$d"); done
for d in 0 1 2 3 4 5 6; do jobs+=("random-barrett-sl-d$d|$P --datasets barrett-sl --dofs $d --methods dtc-random $B32 --out $R/fig3-s7-barrett-dtc-random-sl-d$d"); done
for d in 0 1 2 3 4 5 6; do for s in real sl; do
  jobs+=("everyrow-barrett-$s-d$d|$PY benchmarks/paper_fig3.py --paper --methods dtc-me --batch-size 1 --datasets barrett-$s --dofs $d --resume --out $R/fig3-everyrow-s7-barrett-$s-d$d")
done; done
# then the Fig. 2 grid, resumable: the DTC criteria on one worker, FITC on the other
jobs+=("fig2-dtc|$PY benchmarks/paper_fig2.py --paper --methods me ig cs sb random --resume --out $R/fig2-paper")
# (this job ran the whole grid too, since --paper fixes the methods; it was stopped at 20:20 UTC)
jobs+=("fig2-fitc|$PY benchmarks/paper_fig2.py --paper --methods fitc --resume --out $R/fig2-paper-fitc")
for j in "${jobs[@]}"; do
  name=${j%%|*}; cmd=${j#*|}
  [ -e $R/s7/done/$name ] && continue
  mkdir $R/s7/claims/$name 2>/dev/null || continue
  echo "== $name ($1) start $(date -u +%FT%TZ) load $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "$cmd"
  if $cmd; then mkdir -p $R/s7/done && touch $R/s7/done/$name; echo "== $name done $(date -u +%FT%TZ)"
  else echo "== $name FAILED rc $? $(date -u +%FT%TZ)"; fi
done
echo "worker $1 finished $(date -u +%FT%TZ)"
