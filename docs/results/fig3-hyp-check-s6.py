"""Session 6: the shared SE-ARD hyperparameters of Fig. 3's full GPR / LGP / RFRLS with
ExactGPRegressor's two starts (commit 7849b38) against the cached single-start ones;
the subset NLL of both, per (data set, DoF). Writes results/s6_hyp/hyperparameters_<ds>.json
(the cache format of paper_fig3) and results/s6_hyp/compare.jsonl."""
import json, sys, time
from pathlib import Path
import numpy as np
sys.path.insert(0, "benchmarks")
import paper_fig3 as pf
from greedygp.estimator import ExactGPRegressor
from greedygp.exact import exact_nll_and_grad

R = Path("/work/main/results")
OLD = {"barrett-real": R / "fig3-barrett-real-baselines/hyperparameters.json",
       "barrett-sl": R / "fig3-barrett-sl-baselines/hyperparameters.json",
       "sarcos-real": R / "fig3-sarcos-baselines/hyperparameters.json",
       "sarcos-sl": R / "fig3-sarcos-baselines/hyperparameters.json"}
out = R / "s6_hyp"; out.mkdir(exist_ok=True)
done = {(r["dataset"], r["dof"]) for r in map(json.loads, open(out / "compare.jsonl"))} \
    if (out / "compare.jsonl").exists() else set()

def subset_nll(X, y, hyp):
    # the subset NLL in ExactGPRegressor's standardised units, at given data-unit hyperparameters
    gp = ExactGPRegressor(optimizer=None, optimize_max_samples=None, lengthscale=hyp["lengthscale"],
                          signal_var=hyp["signal_var"], noise_var=hyp["noise_var"],
                          keep_factor=False).fit(X, y)
    return -float(gp.log_marginal_likelihood_value_)

for name in sys.argv[1:]:
    ds = pf.load_dataset(name)
    old = json.loads(OLD[name].read_text())
    for dof in range(7):
        if (name, dof) in done:
            continue
        cache = out / f"hyperparameters_{name}.json"
        t0 = time.process_time()
        hyp, _ = pf.shared_hyperparameters(ds, dof, cache, 1000, 0)
        cpu = time.process_time() - t0
        if ds.X_hyper is not None:
            X, y = ds.X_hyper, ds.Y_hyper[:, dof]
        else:
            n = ds.X_train.shape[0]
            rows = np.sort(np.random.default_rng(0).choice(n, min(1000, n), replace=False))
            X, y = ds.X_train[rows], ds.Y_train[rows, dof]
        o = old[f"{ds.name}/{dof}"]
        rec = {"dataset": name, "dof": dof, "cpu_s": cpu,
               "nll_old": subset_nll(X, y, o), "nll_new": subset_nll(X, y, hyp),
               "changed": not np.allclose(o["lengthscale"], hyp["lengthscale"], rtol=1e-6),
               "ell_old_over_std": (np.asarray(o["lengthscale"]) / X.std(0)).round(3).tolist(),
               "ell_new_over_std": (np.asarray(hyp["lengthscale"]) / X.std(0)).round(3).tolist(),
               "sn2_old": o["noise_var"], "sn2_new": hyp["noise_var"]}
        with open(out / "compare.jsonl", "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(name, dof, "changed" if rec["changed"] else "same", "nll %.1f -> %.1f" % (rec["nll_old"], rec["nll_new"]), "%.0f cpu s" % cpu, flush=True)
