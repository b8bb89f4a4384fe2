#!/bin/bash
# SUPERSEDED by docs/results/queue-s15.sh since the Fig. 2 grid finished (session 15); its snapshot
# files (fig2-paper-partial.csv, fig2-paper-inprogress.tar.gz) gave way to fig2-paper.csv.
# Queue from session 13 on. A session may start on a fresh machine (session 12 did: results/,
# the git worktrees and .venv gone; session 13 found them kept). So the queue sets itself up
# from what is in git, and its progress is snapshotted into git before a session stops.
#
#   bash docs/results/queue-s14.sh setup      # .venv, worktrees, results/ restored from git
#   cp docs/results/queue-s14.sh results/run_s14.sh     # a running bash script must not change
#   for w in a b; do (nohup setsid bash results/run_s14.sh $w >/dev/null 2>&1 &); sleep 3; done
#   bash docs/results/queue-s14.sh snapshot   # before the session stops: CSV + checkpoints
#
# Code (one BLAS thread per worker, autogroup nice 19):
# - Fig. 2 DTC fits: package 8cd4a86 (/work/runs8), as every DTC row of the grid.
# - Fig. 2 FITC fits: package 8cd4a86 with the optimizer states of main's 6d4de35 backported
#   (/work/runs14, branch grid-fitc-states = docs/results/grid-fitc-states.patch on 8cd4a86).
#   It computes FITC bitwise as 8cd4a86 (a FITC m = 200 fit killed, compacted and resumed
#   gave the CSV's NMSE to the last digit), and its checkpoints compact to a few MB, so a
#   FITC fit in progress survives a reset through the snapshot.
# - Fig. 3 FITC at the paper's size (m = 2000, 650 steps, every row): package of main at
#   FIG3_CODE (/work/runs15), with states too.
# - Harness: benchmarks/ of bf5612c everywhere (flock claims, resume fixes).
# Workers a and b: Fig. 2 FITC, then Fig. 2 DTC, then Fig. 3 FITC (a: real SARCOS and real
# Barrett; b: SL SARCOS and SL Barrett).
# Both claim fits one at a time (flock in results/fig2-paper/claims/), so no fit runs twice.
set -u
M=/work/main; R=$M/results; PY=$M/.venv/bin/python
HARNESS=bf5612c
FIG3_CODE=bf14bf7
SNAP_CSV=$M/docs/results/fig2-paper-partial.csv
SNAP_CKPT=$M/docs/results/fig2-paper-inprogress.tar.gz
PATCH=$M/docs/results/grid-fitc-states.patch

worktree() {  # worktree <dir> <package commit> [patch]
  if [ ! -d "$1/src/greedygp" ]; then
    git -C $M worktree prune
    git -C $M worktree add -f --detach "$1" "$2" >/dev/null
    [ -n "${3:-}" ] && git -C "$1" apply "$3"
  fi
  git -C "$1" checkout $HARNESS -- benchmarks
}

case "${1:-}" in
setup)
  [ -x $PY ] || make -C $M install
  worktree /work/runs8 8cd4a86
  worktree /work/runs14 8cd4a86 $PATCH
  worktree /work/runs15 $FIG3_CODE
  mkdir -p $R/s8 $R/fig2-paper
  if [ ! -f $R/fig2-paper/fig2.csv ]; then
    cp $SNAP_CSV $R/fig2-paper/fig2.csv
    echo "restored results/fig2-paper/fig2.csv from $SNAP_CSV"
  fi
  if [ -f $SNAP_CKPT ]; then  # checkpoints not on disk come back from the snapshot
    for d in $(tar -tzf $SNAP_CKPT | grep -o '^[^/]*/checkpoints/[^/]*' | sort -u); do
      if [ ! -d "$R/$d" ]; then tar -C $R -xzf $SNAP_CKPT "$d"; echo "restored $d"; fi
    done
  fi
  echo "$(date -u +%FT%TZ) setup: $(grep -c ',ok.\?$' $R/fig2-paper/fig2.csv) ok rows" >> $R/s8/notes.txt
  exit 0 ;;
snapshot)
  cp $R/fig2-paper/fig2.csv $SNAP_CSV
  # every checkpoint in progress, those with an optimizer state compacted (a copy: a fit
  # may be running on the original), kept if under 20 MB
  T=$(mktemp -d); : > /tmp/ckpt_list
  for d in $R/fig2-paper/checkpoints/* $R/fig3-fitc-paper-*/checkpoints/*; do
    [ -d "$d" ] || continue
    rel=${d#$R/}; mkdir -p "$T/$(dirname "$rel")"; cp -r "$d" "$T/$rel"
    if ls "$T/$rel"/output_*.state >/dev/null 2>&1; then
      PYTHONPATH=$M/src $PY -c "import sys; from greedygp.checkpoint import compact; compact(sys.argv[1])" "$T/$rel" \
        || { echo "snapshot: $rel not compacted, left out"; continue; }
    fi
    [ "$(du -sk "$T/$rel" | cut -f1)" -lt 20480 ] && echo "$rel" >> /tmp/ckpt_list
  done
  if [ -s /tmp/ckpt_list ]; then tar -C $T -czf $SNAP_CKPT -T /tmp/ckpt_list; else rm -f $SNAP_CKPT; fi
  rm -rf "$T"
  echo "snapshot: $(grep -c ',ok.\?$' $SNAP_CSV) ok rows; checkpoints: $(tr '\n' ' ' < /tmp/ckpt_list)"
  exit 0 ;;
a|b) ;;
*) echo "usage: $0 setup|snapshot|a|b" >&2; exit 2 ;;
esac

export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
W=$1
log() { echo "$(date -u +%FT%TZ) worker $W: $*" >> $R/s8/notes.txt; }
echo 19 > /proc/self/autogroup 2>/dev/null  # nice alone does not reach across autogroups
GRID="--m 1400 1600 1800 2000 --method-seeds random=10 sb=1 fitc=1 --resume --out $R/fig2-paper"
fig2() {  # fig2 <worktree> <methods...>
  local wt=$1; shift
  log "Fig. 2 $* (code $wt/src)"
  (cd $wt && PYTHONPATH=$wt/src nice -n 19 $PY benchmarks/paper_fig2.py $GRID --methods "$@" \
     >> $R/s8/fig2-$W.log 2>&1)
  rc=$?; log "Fig. 2 $* rc $rc"; [ "$rc" = 0 ] || exit $rc
}
fig2 /work/runs14 fitc
fig2 /work/runs8 me ig cs sb random
if [ "$W" = a ]; then SETS="real barrett-real"; else SETS="sl barrett-sl"; fi
for D in $SETS; do
  log "Fig. 3 FITC, paper size, $D (code /work/runs15)"
  (cd /work/runs15 && PYTHONPATH=/work/runs15/src nice -n 19 $PY benchmarks/paper_fig3.py --paper \
     --methods fitc --datasets $D --resume --out $R/fig3-fitc-paper-$D >> $R/s8/fig3-fitc-$D.log 2>&1)
  rc=$?; log "Fig. 3 FITC $D rc $rc"
  [ "$rc" = 0 ] || exit $rc
done
