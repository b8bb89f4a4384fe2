"""Collect the Fig. 3(c) / baseline rows (session-3 queues + the lead's queue) into docs/results/."""
import csv, glob, json, subprocess
from pathlib import Path
FIELDS = ["dataset", "dof", "method", "m", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "status"]
KEYS = ("barrett", "sarcos-baselines", "nusvr", "rfrls-curve")
rows = []
for f in sorted(glob.glob("results/fig3-*/fig3.csv")):
    if any(k in f for k in KEYS):
        rows += list(csv.DictReader(open(f)))
def key(r): return (r["dataset"], r["dof"], r["method"], r["m"], r["seed"])
old = set()
for name in ("fig3-barrett.csv", "fig3-baselines.csv", "fig3-rfrls-curve.csv"):
    p = Path("docs/results") / name
    if p.exists():
        old |= {key(r) for r in csv.DictReader(open(p))}
def write(name, sel):
    with open(f"docs/results/{name}", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction="ignore"); w.writeheader()
        w.writerows(sel)
    print(name, len(sel))
write("fig3-barrett.csv", [r for r in rows if r["method"] in ("dtc-me", "dtc-random", "exact")])
write("fig3-baselines.csv", [r for r in rows if r["method"] in ("nusvr", "lgp")
                             or (r["method"] == "rfrls" and r["m"] == "2000")])
write("fig3-rfrls-curve.csv", [r for r in rows if r["method"] == "rfrls" and r["dof"] == "0"])
hyp = {}
for f in sorted(glob.glob("results/fig3-*/hyperparameters.json")):
    hyp.update(json.load(open(f)))
Path("docs/results/fig3-hyperparameters.json").write_text(json.dumps(hyp, indent=1))
runs = json.loads(Path("docs/results/fig3-barrett-baselines-runs.json").read_text())
new = sorted({"/".join(key(r)) for r in rows} - {"/".join(k) for k in old})
runs["lead_queue"] = {
    "commit": open("results/lead_queue_commit.txt").read().strip(),
    "driver": "docs/results/fig3-queue-6218a62.sh, nice 19, one BLAS thread",
    "rows": new,
}
Path("docs/results/fig3-barrett-baselines-runs.json").write_text(
    json.dumps(runs, indent=1, default=float))
print("new rows", len(new))
