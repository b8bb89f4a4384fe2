#!/bin/bash
# Issue 13 item 6 at the paper's scale: the payload experiment from the paper-scale model
# learned from the measured signals (results/pr2-paper-measured), code pinned at /work/runs2
# except the library's C .so (same as 3c33553's)
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=/work/runs2/src:/work/runs2
cd /work/runs2
M=/work/main/results/pr2-paper-measured
while [ ! -f $M/model.ggp ]; do sleep 20; done
sleep 5
git rev-parse HEAD > /work/main/results/pr2-payload-paper.commit
/work/main/.venv/bin/python -m examples.pr2.payload --model $M/model.ggp --train-data $M/data_train.npz \
   --laps 3 --rates 100 --forgetting 0.998 0.99 --issgpr-rows 517783 \
   --out /work/main/results/pr2-payload-paper/100 > /work/main/results/logs/payload_100.log 2>&1 &
/work/main/.venv/bin/python -m examples.pr2.payload --model $M/model.ggp --train-data $M/data_train.npz \
   --laps 3 --rates 1000 --shapes circle --conditions no_adaptation online refit --forgetting 0.99 \
   --out /work/main/results/pr2-payload-paper/1000 > /work/main/results/logs/payload_1000.log 2>&1
wait
echo "payload done"
