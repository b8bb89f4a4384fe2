"""Collect the Fig. 3(c) / baseline rows (session-3 queues, the lead's queue of 6218a62 and
the session-6, -7 and -8 queues) into docs/results/; later rows of a key replace earlier
ones. The every-row DTC+ME runs (results/fig3-everyrow*) are fig3_everyrow_assemble.py's, and the
ablations (results/fig3-s7-ablation-*) are in docs/results.md by hand."""
import csv, glob, json
from pathlib import Path
FIELDS = ["dataset", "dof", "method", "m", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "status"]
KEYS = ("barrett", "sarcos-baselines", "nusvr", "rfrls-curve")
def key(r): return (r["dataset"], r["dof"], r["method"], r["m"], r["seed"])
# one row per key, later sessions last (session 7 last); a session-6 rerun with the two-start hyperparameters
# (results/fig3-s6-hyp-*) replaces the earlier row of the same key
by_key, session6, session7, session8 = {}, set(), set(), set()
for f in sorted(glob.glob("results/fig3-*/fig3.csv"),
                key=lambda f: ("-s8-" in f, "-s7-" in f, "s6-hyp" in f, "-s6" in f, f)):
    if any(k in f for k in KEYS) and "everyrow" not in f and "ablation" not in f:
        for r in csv.DictReader(open(f)):
            by_key[key(r)] = r
            if "-s6" in f:  # the session-6 queues' folders (fig3-*-s6-*, fig3-s6-hyp-*)
                session6.add("/".join(key(r)))
            if "-s7-" in f:
                session7.add("/".join(key(r)))
            if "-s8-" in f:
                session8.add("/".join(key(r)))
rows = list(by_key.values())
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
runs["session6"]["rows"] = sorted(session6 | set(runs["session6"]["rows"]))
runs["session7"] = {
    "commits": {"results/run_s7.sh (docs/results/fig3-queue-s7.sh)": "8cd4a86"},
    "driver": "docs/results/fig3-queue-s7.sh: two workers (one per core) taking jobs in order,"
              " one BLAS thread each, nice 0, beside the lead's tests",
    "rows": sorted(session7 | set(runs.get("session7", {}).get("rows", []))),
}
runs["session8"] = {
    "commits": {"results/fig3-s8-rfrls-curve-sarcos-sl": "384ca43 (src/greedygp as 8cd4a86)"},
    "driver": "one process (python benchmarks/paper_fig3.py --exact-subset 1000 --resume --datasets"
              " sarcos-sl --dofs 0 --methods rfrls --rfrls-features 4000), hyperparameters from"
              " results/fig3-rfrls-curve, beside the two PR2 every-row workers",
    "rows": sorted(session8 | set(runs.get("session8", {}).get("rows", []))),
}
Path("docs/results/fig3-barrett-baselines-runs.json").write_text(
    json.dumps(runs, indent=1, default=float))
print("session-7 rows", len(runs["session7"]["rows"]), "session-8 rows", len(runs["session8"]["rows"]))
