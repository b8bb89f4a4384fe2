"""Merge the Fig. 3 DTC+ME every-row runs (paper's configuration) into docs/results/.

Run from the repository root after the runs of docs/results.md's every-row section:
reads ``results/fig3-everyrow*/fig3.csv`` (one folder per process and session), writes
``docs/results/fig3-everyrow.csv`` (one row per data set and DoF, the first finished
run kept) and ``docs/results/fig3-everyrow-runs.json`` (each folder's machine record),
and prints the markdown table of docs/results.md: every-row NMSE beside the reduced
configuration's (B = 32, M-steps on 5,000 rows: ``docs/results/fig3.csv`` for SARCOS,
m = 2000; ``docs/results/fig3-barrett.csv`` for Barrett, m = 1000).
"""
import csv
import glob
import json
from pathlib import Path

FIELDS = ["dataset", "dof", "method", "m", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "status"]
rows: dict[tuple[str, int], dict] = {}
runs = {}
for path in sorted(glob.glob("results/fig3-everyrow*/fig3.csv")):
    for r in csv.DictReader(open(path)):
        if r["status"] == "ok" and r["method"] == "dtc-me":
            rows.setdefault((r["dataset"], int(r["dof"])), r | {"folder": Path(path).parent.name})
    info = Path(path).with_suffix(".json")
    if info.is_file():
        runs[Path(path).parent.name] = json.loads(info.read_text()).get("machine")
with open("docs/results/fig3-everyrow.csv", "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows[k] for k in sorted(rows))
Path("docs/results/fig3-everyrow-runs.json").write_text(json.dumps(runs, indent=1))
reduced = {(r["dataset"], int(r["dof"])): r
           for name in ("fig3.csv", "fig3-barrett.csv")
           for r in csv.DictReader(open(f"docs/results/{name}")) if r["method"] == "dtc-me"}
print("| data set | DoF | NMSE %, every row, B = 1 | dedup | NMSE %, reduced (B = 32; Barrett"
      " m = 1000) | dedup "
      "| every row / reduced | fit, wall s | run |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
for (ds, dof), r in sorted(rows.items()):
    red = reduced.get((ds, dof))
    e, ed = 100 * float(r["nmse"]), 100 * float(r["nmse_dedup"])
    if red is not None:
        q, qd = 100 * float(red["nmse"]), 100 * float(red["nmse_dedup"])
        cmp = f"{q:.3g} | {qd:.3g} | {e / q:.2f}"
    else:
        cmp = "— | — | —"
    print(f"| {ds} | {dof + 1} | {e:.3g} | {ed:.3g} | {cmp} | {float(r['fit_time']):.0f} "
          f"| {r['folder']} |")
