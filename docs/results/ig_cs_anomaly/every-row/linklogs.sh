#!/bin/bash
# hard-link the evaluation logs of the grid's m = 2000 DTC fits (the harness deletes a
# checkpoint when its row is written; the link keeps the inode and every record appended)
C=/work/main/results/fig2-paper/checkpoints; O=/work/main/results/s15/m2000-logs
while true; do
  for d in $C/dtc-*_m2000_*; do
    [ -d "$d" ] || continue
    n=$(basename $d); mkdir -p $O/$n
    for f in $d/*; do [ -e "$O/$n/$(basename $f)" ] || ln "$f" "$O/$n/" 2>/dev/null; done
  done
  sleep 5
done
