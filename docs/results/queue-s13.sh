#!/bin/bash
# Queue from session 12 on. A session may start on a fresh machine: session 12 did,
# with results/, the git worktrees and .venv gone. So the queue sets itself up from
# what is in git, and its progress is snapshotted into git before a session stops.
#
#   bash docs/results/queue-s13.sh setup      # .venv, worktrees, results/ restored from git
#   cp docs/results/queue-s13.sh results/run_s13.sh     # a running bash script must not change
#   for w in a b; do (nohup setsid bash results/run_s13.sh $w >/dev/null 2>&1 &); sleep 3; done
#   bash docs/results/queue-s13.sh snapshot   # before the session stops: CSV + small checkpoints
#
# Worker a / b:
# 1. The Fig. 2 grid: package code /work/runs8/src = 8cd4a86 (the code of all but the first
#    five fits), harness benchmarks/ of bf5612c (flock claims, resume fixes, --first).
#    Both workers claim fits one at a time (flock in results/fig2-paper/claims/); a fit's
#    checkpoint resumes it only with the same package code. Worker a takes the FITC fits
#    first (--first fitc): they are the longest (1-3 h at m >= 1400) and their evaluation
#    logs are too big for the snapshot, so they must start early in a session to finish.
# 2. Fig. 3 FITC at the paper's size (m = 2000, 650 steps, every row), one DoF after
#    another, each resumable per evaluation: a on real SARCOS then real Barrett, b on SL
#    SARCOS then SL Barrett, package code /work/runs10 (912e454), harness of 898ee42.
# Both run with the worker's autogroup at nice 19, so interactive work keeps its core.
set -u
M=/work/main; R=$M/results; PY=$M/.venv/bin/python
HARNESS=bf5612c
SNAP_CSV=$M/docs/results/fig2-paper-partial.csv
SNAP_CKPT=$M/docs/results/fig2-paper-inprogress.tar.gz

worktree() {  # worktree <dir> <package commit>
  if [ ! -d "$1/src/greedygp" ]; then
    git -C $M worktree prune
    git -C $M worktree add -f "$1" "$2" >/dev/null
  fi
  git -C "$1" checkout $HARNESS -- benchmarks
}

case "${1:-}" in
setup)
  [ -x $PY ] || make -C $M install
  worktree /work/runs8 8cd4a86
  worktree /work/runs10 912e454
  mkdir -p $R/s8 $R/fig2-paper
  if [ ! -f $R/fig2-paper/fig2.csv ]; then
    cp $SNAP_CSV $R/fig2-paper/fig2.csv
    echo "restored results/fig2-paper/fig2.csv from $SNAP_CSV"
  fi
  if [ ! -d $R/fig2-paper/checkpoints ] && [ -f $SNAP_CKPT ]; then
    tar -C $R/fig2-paper -xzf $SNAP_CKPT
    echo "restored the checkpoints of $SNAP_CKPT"
  fi
  echo "$(date -u +%FT%TZ) setup: $(grep -c ',ok.\?$' $R/fig2-paper/fig2.csv) ok rows" >> $R/s8/notes.txt
  exit 0 ;;
snapshot)
  cp $R/fig2-paper/fig2.csv $SNAP_CSV
  # the DTC fits' checkpoints under 5 MB (a FITC log holds a gradient per evaluation,
  # 0.2-0.35 MB each, and is left out)
  (cd $R/fig2-paper && find checkpoints -mindepth 1 -maxdepth 1 -type d -name 'dtc-*' | while read -r d; do
     [ "$(du -sk "$d" | cut -f1)" -lt 5120 ] && echo "$d"; done) > /tmp/ckpt_list
  if [ -s /tmp/ckpt_list ]; then
    tar -C $R/fig2-paper -czf $SNAP_CKPT -T /tmp/ckpt_list
  else
    rm -f $SNAP_CKPT
  fi
  echo "snapshot: $(grep -c ',ok.\?$' $SNAP_CSV) ok rows; checkpoints: $(tr '\n' ' ' < /tmp/ckpt_list)"
  exit 0 ;;
a|b) ;;
*) echo "usage: $0 setup|snapshot|a|b" >&2; exit 2 ;;
esac

export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
# nice alone does not reach across autogroups (each setsid worker is one)
echo 19 > /proc/self/autogroup 2>/dev/null
log "Fig. 2 grid (code /work/runs8/src, autogroup nice 19)"
if [ "$W" = a ]; then ORDER="--first fitc"; else ORDER=""; fi
(cd /work/runs8 && PYTHONPATH=/work/runs8/src nice -n 19 $PY benchmarks/paper_fig2.py --paper \
   $ORDER --out $R/fig2-paper >> $R/s8/fig2-$W.log 2>&1)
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
