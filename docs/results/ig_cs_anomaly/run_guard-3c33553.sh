#!/bin/bash
# Issue 12 item 4: IG and CS at m = 2000 with the EM acceptance guard, code pinned at /work/runs2
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs2/src GREEDYGP_DATA=/work/shared/data
cd /work/runs2
git rev-parse HEAD > /work/main/results/ig_cs_guard.commit
/work/main/.venv/bin/python benchmarks/ig_cs_anomaly.py --out /work/main/results/ig_cs_anomaly --dofs 0 --m 2000 \
   --experiments em --criteria ig cs --tag guard
echo "ig cs guard done rc=$?"
