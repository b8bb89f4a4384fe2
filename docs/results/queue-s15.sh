#!/bin/bash
# Queue from session 15 on: the Fig. 2 grid is complete (docs/results/fig2-paper.csv), so both
# workers run Fig. 3 FITC at the paper's size (issue 11 item 7: m = 2000, 650 steps, every row),
# one DoF at a time, resumable per evaluation and, through the snapshot, across machine resets.
# A session may start on a fresh machine (session 12 did), so the queue sets itself up from
# what is in git, and its progress is snapshotted into git before a session stops.
#
#   bash docs/results/queue-s15.sh setup      # .venv, worktree, results/ restored from git
#   cp docs/results/queue-s15.sh results/run_s15.sh     # a running bash script must not change
#   for w in a b; do (nohup setsid bash results/run_s15.sh $w >/dev/null 2>&1 &); sleep 3; done
#   bash docs/results/queue-s15.sh snapshot   # before the session stops: rows + checkpoints
#
# Packages: docs/results/fig3-fitc-paper/constraints.txt (setup installs them; workers check).
# Code: package of main at FIG3_CODE (/work/runs15, with the optimizer states), harness
# benchmarks/ of bf5612c; one BLAS thread per worker, autogroup nice 19.
# Worker a: real SARCOS, then real Barrett; worker b: SL SARCOS, then SL Barrett.
# Rows: results/fig3-fitc-paper-<set>/fig3.csv, snapshotted to docs/results/fig3-fitc-paper/<set>/.
set -u
M=/work/main; R=$M/results; PY=$M/.venv/bin/python
HARNESS=bf5612c
FIG3_CODE=bf14bf7
SNAP_ROWS=$M/docs/results/fig3-fitc-paper
SNAP_CKPT=$M/docs/results/fig3-fitc-paper-inprogress.tar.gz
SETS="real barrett-real sl barrett-sl"
PINS=$SNAP_ROWS/constraints.txt  # pip freeze of the .venv the fits started in (session 15)

worktree() {  # worktree <dir> <package commit>
  if [ ! -d "$1/src/greedygp" ]; then
    git -C $M worktree prune
    git -C $M worktree add -f --detach "$1" "$2" >/dev/null
  fi
  git -C "$1" checkout $HARNESS -- benchmarks
}

case "${1:-}" in
setup)
  # a fresh machine gets the package versions the fits started with: the package index
  # serves numpy 2.4.6 and scipy 1.17.1 as the newest today, but PyPI lists 2.5.5 and 1.18.1,
  # and an optimizer state is keyed by SciPy's version (a state that does not match is not
  # used; bf14bf7 then restarts the DoF from its first evaluation)
  [ -x $PY ] || PIP_CONSTRAINT=$PINS make -C $M install
  worktree /work/runs15 $FIG3_CODE
  mkdir -p $R/s8
  for D in $SETS; do  # finished rows not on disk come back from the snapshot
    mkdir -p $R/fig3-fitc-paper-$D
    for f in fig3.csv fig3.json hyperparameters.json; do
      if [ -f $SNAP_ROWS/$D/$f ] && [ ! -f $R/fig3-fitc-paper-$D/$f ]; then
        cp $SNAP_ROWS/$D/$f $R/fig3-fitc-paper-$D/$f; echo "restored fig3-fitc-paper-$D/$f"
      fi
    done
  done
  if [ -f $SNAP_CKPT ]; then  # checkpoints not on disk come back from the snapshot
    for d in $(tar -tzf $SNAP_CKPT | grep -o '^[^/]*/checkpoints/[^/]*' | sort -u); do
      if [ ! -d "$R/$d" ]; then tar -C $R -xzf $SNAP_CKPT "$d"; echo "restored $d"; fi
    done
  fi
  echo "$(date -u +%FT%TZ) setup (queue-s15)" >> $R/s8/notes.txt
  exit 0 ;;
snapshot)
  for D in $SETS; do
    for f in fig3.csv fig3.json hyperparameters.json; do
      if [ -f $R/fig3-fitc-paper-$D/$f ]; then
        mkdir -p $SNAP_ROWS/$D; cp $R/fig3-fitc-paper-$D/$f $SNAP_ROWS/$D/$f
      fi
    done
  done
  # every checkpoint in progress, compacted (a copy: a fit may be running on the original),
  # kept if under 20 MB
  T=$(mktemp -d); L=$(mktemp)
  for d in $R/fig3-fitc-paper-*/checkpoints/*; do
    [ -d "$d" ] || continue
    rel=${d#$R/}; mkdir -p "$T/$(dirname "$rel")"; cp -r "$d" "$T/$rel"
    if ls "$T/$rel"/output_*.state >/dev/null 2>&1; then
      PYTHONPATH=$M/src $PY -c "import sys; from greedygp.checkpoint import compact; compact(sys.argv[1])" "$T/$rel" \
        || { echo "snapshot: $rel not compacted, left out"; continue; }
    fi
    [ "$(du -sk "$T/$rel" | cut -f1)" -lt 20480 ] && echo "$rel" >> $L
  done
  if [ -s $L ]; then tar -C $T -czf $SNAP_CKPT -T $L; else rm -f $SNAP_CKPT; fi
  echo "snapshot: rows $(cat $SNAP_ROWS/*/fig3.csv 2>/dev/null | grep -c ',fitc,'); checkpoints: $(tr '\n' ' ' < $L)"
  rm -rf "$T" "$L"
  exit 0 ;;
a|b) ;;
*) echo "usage: $0 setup|snapshot|a|b" >&2; exit 2 ;;
esac

export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1
# refuse to run on other numpy / scipy / scikit-learn than the pinned ones (see setup)
for pkg in numpy scipy scikit-learn; do
  want=$(grep -i "^$pkg==" $PINS | cut -d= -f3)
  have=$($PY -c "from importlib.metadata import version; print(version('$pkg'))")
  if [ "$want" != "$have" ]; then
    echo "$(date -u +%FT%TZ) worker $W: $pkg $have, not the pinned $want; not started" >> $R/s8/notes.txt
    exit 3
  fi
done
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
echo 19 > /proc/self/autogroup 2>/dev/null  # nice alone does not reach across autogroups
if [ "$W" = a ]; then MINE="real barrett-real"; else MINE="sl barrett-sl"; fi
for D in $MINE; do
  log "Fig. 3 FITC, paper size, $D (code /work/runs15)"
  (cd /work/runs15 && PYTHONPATH=/work/runs15/src nice -n 19 $PY benchmarks/paper_fig3.py --paper \
     --methods fitc --datasets $D --resume --out $R/fig3-fitc-paper-$D >> $R/s8/fig3-fitc-$D.log 2>&1)
  rc=$?; log "Fig. 3 FITC $D rc $rc"
  [ "$rc" = 0 ] || exit $rc
done
