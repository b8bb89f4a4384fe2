"""Collect the Fig. 3(c) / baseline rows (session-3 queues, the lead's queue of 6218a62 and
the session-6 queues) into docs/results/; later rows of a key replace earlier ones."""
import csv, glob, json
from pathlib import Path
FIELDS = ["dataset", "dof", "method", "m", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "status"]
KEYS = ("barrett", "sarcos-baselines", "nusvr", "rfrls-curve")
def key(r): return (r["dataset"], r["dof"], r["method"], r["m"], r["seed"])
# one row per key, later sessions last; a session-6 rerun with the two-start hyperparameters
# (results/fig3-s6-hyp-*) replaces the earlier row of the same key
by_key, session6 = {}, set()
for f in sorted(glob.glob("results/fig3-*/fig3.csv"), key=lambda f: ("s6-hyp" in f, "-s6" in f, f)):
    if any(k in f for k in KEYS):
        for r in csv.DictReader(open(f)):
            by_key[key(r)] = r
            if "s6-hyp" in f:
                session6.add("/".join(key(r)))
rows = list(by_key.values())
# rows new since the last assembly (the docs CSVs) are this session's
before = set()
for name in ("fig3-barrett.csv", "fig3-baselines.csv", "fig3-rfrls-curve.csv"):
    p = Path("docs/results") / name
    if p.exists():
        before |= {key(r) for r in csv.DictReader(open(p))}
session6 |= {"/".join(k) for k in by_key if k not in before}
def write(name, sel):
    with open(f"docs/results/{name}", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction="ignore"); w.writeheader()
        w.writerows(sel)
    print(name, len(sel))
write("fig3-barrett.csv", [r for r in rows if r["method"] in ("dtc-me", "dtc-random", "exact",
                                                              "fitc")])
write("fig3-baselines.csv", [r for r in rows if r["method"] in ("nusvr", "lgp")
                             or (r["method"] == "rfrls" and r["m"] == "2000")])
write("fig3-rfrls-curve.csv", [r for r in rows if r["method"] == "rfrls" and r["dof"] == "0"])
hyp = {}
for f in sorted(glob.glob("results/fig3-*/hyperparameters.json")):
    hyp.update(json.load(open(f)))
Path("docs/results/fig3-hyperparameters.json").write_text(json.dumps(hyp, indent=1))
runs = json.loads(Path("docs/results/fig3-barrett-baselines-runs.json").read_text())
runs["session6"] = {
    "commits": {"results/run_s6_*.sh": "dd035a5",
                "results/run_s6b_*.sh, results/run_s6_hyp_rerun.sh": "7849b38"},
    "driver": "docs/results/fig3-queue-s6.sh, one BLAS thread, nice 0, beside two helpers",
    "rows": sorted(session6 | set(runs.get("session6", {}).get("rows", []))),
}
Path("docs/results/fig3-barrett-baselines-runs.json").write_text(
    json.dumps(runs, indent=1, default=float))
print("session-6 rows", len(runs["session6"]["rows"]))
