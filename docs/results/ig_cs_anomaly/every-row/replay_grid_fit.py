"""Refit a finished grid fit from its (hard-linked) evaluation log: the replay gives the
fitted hyperparameters and NLL trace that the grid's CSV does not keep, and the NMSE
must equal the CSV row's (a check that the replay retraced the fit).
Run from /work/runs8 with PYTHONPATH=/work/runs8/src (code 8cd4a86, as the grid)."""
import json, shutil, sys, tempfile
from pathlib import Path
import numpy as np
sys.path.insert(0, "/work/runs8")
from benchmarks._paper_common import make_estimator, checkpointed_fit_and_score
from greedygp.datasets import load_sarcos

name = sys.argv[1]                      # e.g. dtc-ig_m2000_seed0
method, m, seed = name.rsplit("_m", 1)[0], int(name.split("_m")[1].split("_")[0]), int(name.split("seed")[1])
cfg = {"n_em_iter": 10, "fitc_steps": None, "fitc_opt_samples": None,
       "m_step_max_samples": None, "batch_size": 1}
ds = load_sarcos("real"); dedup = ds.deduplicated()
tmp = Path(tempfile.mkdtemp()) / name
shutil.copytree(f"/work/main/results/s15/m2000-logs/{name}", tmp)
est = make_estimator(method, m, seed, cfg)
row = checkpointed_fit_and_score(est, ds, 0, dedup, tmp, True)
h = est.predictors_[0].hyperparameters   # standardised units, as the IG/CS tables
out = {"fit": name, "row": row, "nll_trace": [float(v) for v in est.nll_trace_[0]],
       "lengthscale": [float(v) for v in np.ravel(h.lengthscale)],
       "signal_var": float(h.signal_var), "noise_var": float(h.noise_var),
       "active_set": [int(i) for i in est.active_set_[0]]}
Path("/work/main/results/s15/replayed").mkdir(exist_ok=True)
json.dump(out, open(f"/work/main/results/s15/replayed/{name}.json", "w"), indent=1)
print(name, row["nmse"], row["replayed_evaluations"], row["session_fit_time"])
