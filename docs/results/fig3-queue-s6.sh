# Session 6 queues as they ran (paths are this machine's): part 1 (code dd035a5), part 2 (7849b38),
# the hyperparameter check and rerun (7849b38). Part 1's bash parents were stopped after its
# running fits, and part 2 continued each queue from there.

# ===== results/run_s6_real.sh (the _sl twin differs only in real -> sl)
#!/bin/bash
# Session 6 queue for barrett-real / sarcos-real, code pinned at /work/runs3 (dd035a5)
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs3/src
cd /work/runs3
R=/work/main/results
PY=/work/main/.venv/bin/python
P="$PY benchmarks/paper_fig3.py --exact-subset 1000 --resume"
git rev-parse HEAD > $R/s6_real.commit
date -u; uptime
# 1. Barrett full GPR / LGP / RFRLS, the DoFs not yet run (cached hyperparameters reused)
for dof in 5 6; do
  $P --datasets barrett-real --dofs $dof --methods exact lgp rfrls --out $R/fig3-barrett-real-baselines
done
date -u
# 2. Fig. 3 DTC+ME in the paper's configuration (every row, B = 1, m = 2000, 10 EM): SARCOS DoF 3-7
for dof in 2 3 4 5 6; do
  $PY benchmarks/paper_fig3.py --paper --methods dtc-me --batch-size 1 --datasets sarcos-real      --dofs $dof --resume --out $R/fig3-everyrow-s6-sarcos-real
  date -u
done
# 3. the same on Barrett, every DoF
for dof in 0 1 2 3 4 5 6; do
  $PY benchmarks/paper_fig3.py --paper --methods dtc-me --batch-size 1 --datasets barrett-real      --dofs $dof --resume --out $R/fig3-everyrow-s6-barrett-real
  date -u
done
# 4. nu-SVR, FITC (reduced), DTC+random (reduced) on Barrett
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real sarcos-real --dofs $dof --methods nusvr      --svr-cv-samples 1000 --svr-max-train 4000 --out $R/fig3-nusvr-s6-real
done
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real --dofs $dof --methods fitc --out $R/fig3-barrett-fitc-s6-real
done
echo "queue real done"; date -u

# ===== results/run_s6b_real.sh (the _sl twin differs only in real -> sl)
#!/bin/bash
# Session 6 queue, part 2, for real: code at /work/runs4 (7849b38: fits are checkpointed, so
# --resume continues an interrupted fit in a later session)
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs4/src
cd /work/runs4
R=/work/main/results
PY=/work/main/.venv/bin/python
P="$PY benchmarks/paper_fig3.py --exact-subset 1000 --resume"
git rev-parse HEAD > $R/s6b_real.commit
while kill -0 $1 2>/dev/null; do sleep 10; done   # the part-1 fit still running
date -u
for dof in 2 3 4 5 6; do
  $PY benchmarks/paper_fig3.py --paper --methods dtc-me --batch-size 1 --datasets sarcos-real      --dofs $dof --resume --out $R/fig3-everyrow-s6-sarcos-real
  date -u
done
for dof in 1 2 3 4 5 6; do
  $P --datasets barrett-real --dofs $dof --methods dtc-me --m 1000      --batch-size 32 --m-step-max-samples 5000 --out $R/fig3-barrett-dtc
  date -u
done
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real sarcos-real --dofs $dof --methods nusvr      --svr-cv-samples 1000 --svr-max-train 4000 --out $R/fig3-nusvr-s6-real
  date -u
done
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real --dofs $dof --methods fitc --out $R/fig3-barrett-fitc-s6-real
done
for dof in 0 1 2 3 4 5 6; do
  $P --datasets barrett-real --dofs $dof --methods dtc-random --m 1000      --batch-size 32 --m-step-max-samples 5000 --out $R/fig3-barrett-dtc-random-s6-real
done
echo "queue b real done"; date -u

# ===== results/run_s6_hyp_rerun.sh (the _sl twin differs only in real -> sl)
#!/bin/bash
# Session 6: rerun full GPR / LGP / RFRLS where ExactGPRegressor's two starts changed the
# shared hyperparameters (subset NLL lower by more than 1), code /work/runs4 (7849b38)
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs4/src
cd /work/runs4
R=/work/main/results
PY=/work/main/.venv/bin/python
while kill -0 $1 2>/dev/null; do sleep 10; done
date -u
$PY - <<'PYEOF' > $R/s6_hyp/changed.txt
import json
for r in map(json.loads, open("/work/main/results/s6_hyp/compare.jsonl")):
    if r["nll_new"] < r["nll_old"] - 1.0:
        print(r["dataset"], r["dof"])
PYEOF
cat $R/s6_hyp/changed.txt
while read ds dof; do
  O=$R/fig3-s6-hyp-$ds; mkdir -p $O
  cp $R/s6_hyp/hyperparameters_$ds.json $O/hyperparameters.json
  $PY benchmarks/paper_fig3.py --exact-subset 1000 --resume --datasets $ds --dofs $dof \
     --methods exact lgp rfrls --out $O
  date -u
done < $R/s6_hyp/changed.txt
echo "hyp rerun done"

# the check itself: docs/results/fig3-hyp-check-s6.py (results/s6_hyp_check.py as it ran)
