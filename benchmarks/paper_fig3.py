"""Paper Fig. 3: NMSE per DoF (all 7) on real and SL SARCOS (a, b) and real and SL Barrett (c).

Methods: DTC+ME (generalized EM), FITC (optimized pseudo-inputs), full GPR
(hyperparameters from a random subset, or from the data set's ``X_hyper`` rows where
it has them, as the Barrett files do; exact prediction on all n) and DTC+random; and
the paper's other methods ([5], [12]), from ``greedygp.baselines``: ``nusvr``
(nu-SVR, C / nu / gamma by 3-fold CV on a subset), ``rfrls`` (random Fourier features
+ regularised least squares, ``--rfrls-features`` D; several values give the curve
over D) and ``lgp`` (local GPs). RFRLS and LGP take the same SE-ARD hyperparameters
as the full GPR, fitted once per (data set, DoF) and kept in ``<out>/hyperparameters.json``;
their fit time includes that fit.
Peers (scikit-learn, GPyTorch, GPflow) come from ``benchmarks/peers.py``; pass its
CSV with ``--peers-csv`` to draw them in the same figure.

    python benchmarks/paper_fig3.py            # budget defaults (fit a 2-core machine)
    python benchmarks/paper_fig3.py --paper    # the paper's m = 2000, 650 FITC steps
    python benchmarks/paper_fig3.py --tiny     # CI smoke run

The paper's configuration (DTC+ME m = 2000 with 10 EM steps, FITC m = 2000 with 650
steps) is ``--paper``; on a 2-core machine one FITC evaluation at m = 2000, n = 14k
takes seconds, so 650 of them for 14 outputs take many hours. The defaults are the
reduced configuration that produced ``docs/results.md`` (DTC m = 500 with M-steps on
3000 rows, FITC m = 300 with 300 steps optimized on 4000 rows, full-GPR
hyperparameters from 1000 rows). On the shared 2-core machine (load 8-11) that took
about 12 min per output (all four methods) with single-threaded BLAS; it was not timed on an
idle machine, so whether all 14 outputs fit in an hour there is not measured.

Writes ``<out>/fig3.csv`` (rows appended as they finish; ``--resume`` skips the fits
that have an ``ok`` row, retries those that failed, and refuses to add to a CSV written
with other settings), ``<out>/fig3.json`` (machine, code version, configuration and
rows) and ``<out>/fig3.png``.

The greedygp fits (dtc-*, fitc, exact-dtc-hyp) log their NLL + gradient evaluations
in ``<out>/checkpoints/<data set>_dof<DoF>_<method>_m<m>/`` (:mod:`greedygp.checkpoint`),
removed once the row is written: with ``--resume`` a fit interrupted in the middle
(a session's end, a kill) continues from its last logged evaluation and writes the row
an uninterrupted fit writes; its ``fit_time`` is this session's seconds plus those the
replayed evaluations took before, and ``fig3.json`` says ``resumed``,
``session_fit_time``, ``replayed_evaluations`` and ``replayed_seconds``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check_dofs, dof_index  # noqa: E402
from _paper_common import (  # noqa: E402
    SUBSET_HYPERPARAMETER_METHODS,
    ResultWriter,
    check_resumable,
    checkpointed_fit_and_score,
    code_version,
    fit_and_record,
    machine_info,
    make_estimator,
    print_machine,
    read_csv,
)
from tqdm import tqdm  # noqa: E402

from greedygp.baselines import subset_hyperparameters  # noqa: E402
from greedygp.datasets import Dataset, load_barrett, load_sarcos  # noqa: E402

FIELDS = ["dataset", "dof", "method", "m", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "status"]
LABELS = {"dtc-me": "DTC+ME", "fitc": "FITC", "exact": "full GPR (subset hyp.)",
          "dtc-random": "DTC+random", "exact-dtc-hyp": "full GPR (DTC+ME hyp.)",
          "nusvr": "nu-SVR", "rfrls": "RFRLS", "lgp": "LGP"}
#: settings that change the numbers (the sizes are in each row's m); a resumed run must
#: use the same ones
RESULT_SETTINGS = ("n_em_iter", "batch_size", "m_step_max_samples", "fitc_steps",
                   "fitc_opt_samples", "exact_subset", "lgp_threshold", "lgp_max_size",
                   "lgp_predict_models", "svr_cv_samples", "svr_max_train", "seed", "n_train")
KEY = ("dataset", "dof", "method", "m", "seed")
#: --datasets names (the bare "real" / "sl" are SARCOS)
DATASETS = {"real": ("sarcos", "real"), "sl": ("sarcos", "sl"),
            "sarcos-real": ("sarcos", "real"), "sarcos-sl": ("sarcos", "sl"),
            "barrett-real": ("barrett", "real"), "barrett-sl": ("barrett", "sl")}


def _label(r: dict) -> str:
    m = int(float(r.get("m") or 0))
    size = "D" if r["method"] == "rfrls" else "m"
    return LABELS.get(r["method"], r["method"]) + (f" {size}={m}" if m else "")


def load_dataset(name: str, root: str | None = None) -> Dataset:
    """One of :data:`DATASETS` by name."""
    if name not in DATASETS:
        raise ValueError(f"unknown data set {name!r}; choose from {sorted(DATASETS)}")
    family, kind = DATASETS[name]
    return (load_barrett if family == "barrett" else load_sarcos)(kind, root=root)


def shared_hyperparameters(ds: Dataset, dof: int, cache_path: Path, n_subset: int,
                           seed: int) -> tuple[dict, float]:
    """SE-ARD hyperparameters for one output and the seconds their fit took, cached.

    From ``ds.X_hyper`` where the data set provides it, else from ``n_subset`` random
    training rows (the rows ``ExactGPRegressor(n_subset, random_state=seed)`` uses).
    """
    import json
    import time

    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    key = f"{ds.name}/{dof}"
    # what the entry was computed from: a run on other rows (``--n-train`` keeps the
    # data set's name), another subset size or seed in the same --out must not reuse it
    # (entries written before these were recorded are taken as they are)
    settings = {"n_train": int(ds.X_train.shape[0]), "n_subset": int(n_subset), "seed": int(seed)}
    if key not in cache or cache[key].get("settings", settings) != settings:
        if ds.X_hyper is not None:
            X, y, source = ds.X_hyper, ds.Y_hyper[:, dof], f"X_hyper ({len(ds.X_hyper)} rows)"
        else:
            n = ds.X_train.shape[0]
            rows = np.sort(np.random.default_rng(seed).choice(n, min(n_subset, n),
                                                               replace=False))
            X, y = ds.X_train[rows], ds.Y_train[rows, dof]
            source = f"{len(rows)} random training rows (seed {seed})"
        t0 = time.perf_counter()
        hyp = subset_hyperparameters(X, y, random_state=seed)
        cache[key] = {"lengthscale": hyp["lengthscale"].tolist(),
                      "signal_var": hyp["signal_var"], "noise_var": hyp["noise_var"],
                      "fit_time": time.perf_counter() - t0, "source": source,
                      "settings": settings}
        cache_path.write_text(json.dumps(cache, indent=1))
    entry = cache[key]
    hyp = {"lengthscale": np.asarray(entry["lengthscale"]), "signal_var": entry["signal_var"],
           "noise_var": entry["noise_var"]}
    return hyp, float(entry["fit_time"])


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--datasets", nargs="+", default=["real", "sl"],
                   help=f"from {sorted(DATASETS)} (real, sl: SARCOS)")
    p.add_argument("--dofs", type=dof_index, nargs="+", default=list(range(7)), help="0-based")
    p.add_argument("--methods", nargs="+", default=["dtc-me", "fitc", "exact", "dtc-random"],
                   help="dtc-me, dtc-random, fitc, exact, exact-dtc-hyp (full GPR with the "
                        "hyperparameters DTC+ME learned), nusvr, rfrls, lgp")
    p.add_argument("--m", type=int, default=500, help="DTC active-set size")
    p.add_argument("--n-em-iter", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=1,
                   help="DTC points inserted per block (1: the paper)")
    p.add_argument("--optimize-max-samples", "--m-step-max-samples",
                   dest="m_step_max_samples", type=int, default=3000)
    p.add_argument("--fitc-m", type=int, default=300)
    p.add_argument("--fitc-steps", type=int, default=300)
    p.add_argument("--fitc-opt-samples", type=int, default=4000,
                   help="optimize FITC on this many rows (0: all rows, as in the paper)")
    p.add_argument("--exact-subset", type=int, default=1000)
    p.add_argument("--rfrls-features", type=int, nargs="+", default=[2000],
                   help="RFRLS feature counts D (one row per D)")
    p.add_argument("--lgp-threshold", type=float, default=0.5, help="LGP w_gen")
    p.add_argument("--lgp-max-size", type=int, default=1000, help="rows per local model")
    p.add_argument("--lgp-predict-models", type=int, default=4,
                   help="local models averaged per prediction")
    p.add_argument("--svr-cv-samples", type=int, default=2000,
                   help="rows of the nu-SVR grid search")
    p.add_argument("--svr-max-train", type=int, default=None,
                   help="cap on the nu-SVR's final training rows (default all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-root", default=None)
    p.add_argument("--n-train", type=int, default=None, help="random training subset")
    p.add_argument("--peers-csv", default=None, help="CSV from benchmarks/peers.py")
    p.add_argument("--out", default="results/fig3")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--plot-only", nargs="*", default=None, metavar="CSV",
                   help="only redraw fig3.png in --out from these fig3 CSVs (default: its own)")
    p.add_argument("--paper", action="store_true", help="m = 2000, FITC 650 steps on all rows")
    p.add_argument("--tiny", action="store_true", help="CI configuration")
    a = p.parse_args(argv)
    if a.paper:
        a.m, a.fitc_m, a.fitc_steps, a.fitc_opt_samples = 2000, 2000, 650, 0
        a.m_step_max_samples, a.exact_subset = None, 2000
    if a.tiny:
        a.datasets, a.dofs, a.m, a.fitc_m, a.fitc_steps = ["real"], [0], 15, 10, 5
        a.n_em_iter, a.exact_subset, a.n_train, a.fitc_opt_samples = 2, 100, 300, 0
    return a


def plot(rows: list[dict], peers: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({r["dataset"] for r in rows})
    ncols = min(len(datasets), 2)
    nrows = -(-len(datasets) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(8 * ncols, 4.5 * nrows), squeeze=False)
    for ax in axes.ravel()[len(datasets):]:
        ax.set_visible(False)
    for ax, dsname in zip(axes.ravel(), datasets, strict=False):
        series: dict[str, dict[int, float]] = {}
        for r in rows:
            if r["dataset"] == dsname:
                series.setdefault(_label(r), {})[int(r["dof"])] = 100 * r["nmse"]
        for r in peers:
            if r.get("dataset") == dsname and r.get("status") == "ok":
                series.setdefault(str(r["peer"]), {})[int(r["dof"])] = 100 * r["nmse"]
        dofs = sorted({d for s in series.values() for d in s})
        width = 0.8 / max(len(series), 1)
        for i, (name, vals) in enumerate(series.items()):
            x = np.arange(len(dofs)) + (i - (len(series) - 1) / 2) * width
            ax.bar(x, [vals.get(d, np.nan) for d in dofs], width, label=name)
        ax.set_xticks(np.arange(len(dofs)), [str(d + 1) for d in dofs])
        ax.set(xlabel="degree of freedom", ylabel="NMSE [%] (published test set)",
               title=dsname, yscale="log")
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> Path:
    a = parse_args(argv)
    if a.plot_only is not None:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = [r for c in (a.plot_only or [out / "fig3.csv"]) for r in read_csv(Path(c))
                if r.get("status") == "ok"]
        peers = read_csv(Path(a.peers_csv)) if a.peers_csv else []
        plot(rows, peers, out / "fig3.png", f"from {', '.join(map(str, a.plot_only or []))}")
        print(f"wrote {out / 'fig3.png'}")
        return out
    info = machine_info()
    info["config"] = vars(a)
    info["code_version"] = code_version()
    print_machine(info)
    out = Path(a.out)
    check_resumable(out, "fig3", a, RESULT_SETTINGS)
    w = ResultWriter(out, "fig3", info, FIELDS, resume=a.resume, key=KEY)
    cfg = {"n_em_iter": a.n_em_iter, "fitc_steps": a.fitc_steps,
           "fitc_opt_samples": a.fitc_opt_samples or None, "exact_subset": a.exact_subset,
           "m_step_max_samples": a.m_step_max_samples,
           "batch_size": a.batch_size, "lgp_threshold": a.lgp_threshold,
           "lgp_max_size": a.lgp_max_size, "lgp_predict_models": a.lgp_predict_models,
           "svr_cv_samples": a.svr_cv_samples, "svr_max_train": a.svr_max_train}
    sizes = {"dtc-me": a.m, "dtc-random": a.m, "fitc": a.fitc_m, "exact": 0, "exact-dtc-hyp": a.m,
             "nusvr": 0, "lgp": 0}
    for d in a.datasets:
        if d not in DATASETS:
            raise SystemExit(f"unknown data set {d!r}; choose from {sorted(DATASETS)}")
    todo = [(d, dof, meth, m) for d in a.datasets for dof in a.dofs for meth in a.methods
            for m in (a.rfrls_features if meth == "rfrls" else [sizes.get(meth, a.m)])
            if not w.done(dataset="-".join(DATASETS[d]), dof=float(dof), method=meth,
                          m=float(m), seed=float(a.seed), status="ok")]
    hyp_cache = out / "hyperparameters.json"
    cache: dict = {}
    bar = tqdm(todo, desc="fig3", unit="fit")
    for dname, dof, method, m in bar:
        if dname not in cache:
            ds = load_dataset(dname, root=a.data_root)
            check_dofs(a.dofs, ds.Y_train.shape[1], ds.name)
            if a.n_train:
                ds = ds.subsample_train(a.n_train, seed=a.seed)
            cache[dname] = (ds, ds.deduplicated())
            tqdm.write(f"{ds.name}: n={ds.X_train.shape[0]}, test={ds.X_test.shape[0]}, "
                       f"dedup test={cache[dname][1].X_test.shape[0]}")
        ds, dedup = cache[dname]
        bar.set_postfix_str(f"{dname} DoF {dof + 1} {method}")
        checkpoint = out / "checkpoints" / f"{ds.name}_dof{dof}_{method}_m{m}"

        def fit(ds=ds, dedup=dedup, dof=dof, method=method, m=m, checkpoint=checkpoint):
            hyp_time = 0.0
            mcfg = dict(cfg, hyp=None)
            if method in SUBSET_HYPERPARAMETER_METHODS or (method == "exact"
                                                           and ds.X_hyper is not None):
                mcfg["hyp"], hyp_time = shared_hyperparameters(ds, dof, hyp_cache,
                                                               a.exact_subset, a.seed)
            row = checkpointed_fit_and_score(make_estimator(method, m, a.seed, mcfg), ds, dof,
                                             dedup, checkpoint, a.resume)
            row["fit_time"] += hyp_time  # the shared hyperparameter fit is part of learning
            return row

        fit_and_record(w, {"dataset": ds.name, "dof": dof, "method": method, "m": m,
                           "seed": a.seed}, fit, checkpoint,
                       f"{ds.name} DoF {dof + 1} {method:10s}")
    w.flush_json()
    peers = read_csv(Path(a.peers_csv)) if a.peers_csv and Path(a.peers_csv).is_file() else []
    ok = [r for r in w.rows if r.get("status") == "ok"]
    plot(ok, peers, out / "fig3.png",
         f"DTC m={a.m} ({a.n_em_iter} EM), FITC m={a.fitc_m} ({a.fitc_steps} steps), "
         f"full GPR subset {a.exact_subset}; {info.get('cpu_model', '')}, "
         f"{info['cpu_count']} cores")
    print(f"wrote {w.csv_path}, {w.json_path}, {out / 'fig3.png'}")
    return out


if __name__ == "__main__":
    main()
