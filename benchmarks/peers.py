"""Peers a user would pick instead of greedygp, on the same SARCOS splits (DESIGN §5).

* ``sklearn-subset``: scikit-learn's exact ``GaussianProcessRegressor`` (SE-ARD +
  white noise, L-BFGS on its marginal likelihood) trained on a random subset;
* ``gpytorch-sgpr``: GPyTorch's ``InducingPointKernel`` (Titsias SGPR), Adam, float64, CPU;
* ``gpflow-sgpr`` / ``gpflow-fitc``: GPflow's ``SGPR`` and ``GPRFITC``, SciPy L-BFGS-B.

Every peer gets the same standardized data, m inducing points initialised from the
same random training subset, and the same initial hyperparameters as greedygp
(length scales ``sqrt(d)``, ``sf2 = 1``, ``sn2 = 0.01`` in standardized units).
Peers are optional: one that does not import is recorded as ``not installed`` and
skipped. The heavy ones (torch, tensorflow) may live in their own virtual
environments; run this script once per environment with ``--resume`` and the rows
land in the same CSV::

    .venv/bin/python benchmarks/peers.py --peers sklearn-subset
    /path/to/torch-venv/bin/python benchmarks/peers.py --peers gpytorch-sgpr --resume
    /path/to/gpflow-venv/bin/python benchmarks/peers.py --peers gpflow-sgpr gpflow-fitc --resume
    python benchmarks/peers.py --tiny          # CI smoke run (whatever is installed)

Writes ``<out>/peers.csv`` (rows appended as they finish) and ``<out>/peers.json``
(every session's machine, interpreter, code version and configuration; each row its
``session`` and ``code_version``), with the paper scripts' resume rules
(``benchmarks/_paper_common.py``): ``--resume`` skips the (data set, DoF, peer, m,
steps, seed) fits that have an ``ok`` row, retries those that failed, ends a last CSV
line cut short by a kill before it appends, and refuses to add to results written with
other :data:`RESULT_SETTINGS`. The peers that did not import are listed in the
session's ``not_installed``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check_dofs, dof_index  # noqa: E402
from _paper_common import (  # noqa: E402
    ResultWriter,
    check_resumable,
    code_version,
    fit_and_record,
    machine_info,
    print_machine,
)
from tqdm import tqdm  # noqa: E402

from greedygp.datasets import load_sarcos, nmse  # noqa: E402

FIELDS = ["dataset", "dof", "peer", "m", "steps", "seed", "fit_time", "predict_time", "nmse",
          "nmse_dedup", "version", "status"]
ALL_PEERS = ["sklearn-subset", "gpytorch-sgpr", "gpflow-sgpr", "gpflow-fitc"]
#: the fields that name one fit (a row's ``m`` is ``--subset`` for sklearn-subset)
KEY = ("dataset", "dof", "peer", "m", "steps", "seed")
#: settings that change the numbers; a resumed run must use the same ones. All of a
#: run's peers draw from one generator (the pseudo-inputs Z, ``--m`` of them, first,
#: then sklearn's subset), so sklearn-subset's rows depend on ``--m`` too
RESULT_SETTINGS = ("m", "steps", "subset", "seed", "n_train")


def _init(d: int) -> tuple[np.ndarray, float, float]:
    return np.full(d, np.sqrt(d)), 1.0, 0.01


def fit_sklearn(X, y, Z, steps, subset, rng):
    import sklearn
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel
    from sklearn.gaussian_process.kernels import ConstantKernel as C

    ell, sf2, sn2 = _init(X.shape[1])
    idx = np.sort(rng.choice(X.shape[0], size=min(subset, X.shape[0]), replace=False))
    kernel = C(sf2, (1e-4, 1e3)) * RBF(ell, (1e-3, 1e4)) + WhiteKernel(sn2, (1e-7, 10.0))
    gp = GaussianProcessRegressor(kernel, alpha=0.0, n_restarts_optimizer=0)
    gp.fit(X[idx], y[idx])
    return gp.predict, sklearn.__version__


def fit_gpytorch(X, y, Z, steps, subset, rng):
    import gpytorch
    import torch

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", os.cpu_count() or 1)))
    ell, sf2, sn2 = _init(X.shape[1])
    Xt, yt = torch.as_tensor(X), torch.as_tensor(y)

    class SGPR(gpytorch.models.ExactGP):
        def __init__(self, lik):
            super().__init__(Xt, yt, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            base = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=X.shape[1]))
            base.base_kernel.lengthscale = torch.as_tensor(ell)
            base.outputscale = sf2
            self.covar_module = gpytorch.kernels.InducingPointKernel(
                base, inducing_points=torch.as_tensor(Z.copy()), likelihood=lik)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(
                self.mean_module(x), self.covar_module(x))

    lik = gpytorch.likelihoods.GaussianLikelihood()
    lik.noise = sn2
    model = SGPR(lik)
    model.train()
    lik.train()
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
    for _ in range(steps):
        opt.zero_grad()
        loss = -mll(model(Xt), yt)
        loss.backward()
        opt.step()
    model.eval()
    lik.eval()

    def predict(Xs):
        with torch.no_grad(), gpytorch.settings.fast_pred_var():
            return model(torch.as_tensor(Xs)).mean.numpy()

    return predict, f"gpytorch {gpytorch.__version__}, torch {torch.__version__}"


def _fit_gpflow(kind, X, y, Z, steps, subset, rng):
    import gpflow

    ell, sf2, sn2 = _init(X.shape[1])
    kern = gpflow.kernels.SquaredExponential(variance=sf2, lengthscales=ell)
    model_cls = gpflow.models.SGPR if kind == "sgpr" else gpflow.models.GPRFITC
    model = model_cls((X, y[:, None]), kern, inducing_variable=Z.copy(), noise_variance=sn2)
    gpflow.optimizers.Scipy().minimize(model.training_loss, model.trainable_variables,
                                       options={"maxiter": steps})

    def predict(Xs):
        return model.predict_f(Xs)[0].numpy()[:, 0]

    return predict, f"gpflow {gpflow.__version__}"


PEERS = {
    "sklearn-subset": fit_sklearn,
    "gpytorch-sgpr": fit_gpytorch,
    "gpflow-sgpr": lambda *a: _fit_gpflow("sgpr", *a),
    "gpflow-fitc": lambda *a: _fit_gpflow("fitc", *a),
}
_IMPORTS = {"sklearn-subset": "sklearn", "gpytorch-sgpr": "gpytorch",
            "gpflow-sgpr": "gpflow", "gpflow-fitc": "gpflow"}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--peers", nargs="+", default=ALL_PEERS, choices=ALL_PEERS)
    p.add_argument("--datasets", nargs="+", default=["real", "sl"])
    p.add_argument("--dofs", type=dof_index, nargs="+", default=list(range(7)), help="0-based")
    p.add_argument("--m", type=int, default=500, help="inducing points (sparse peers)")
    p.add_argument("--steps", type=int, default=200,
                   help="optimizer iterations (L-BFGS for GPflow, Adam for GPyTorch)")
    p.add_argument("--subset", type=int, default=1000, help="rows for sklearn's exact GPR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-train", type=int, default=None)
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default="results/peers")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--tiny", action="store_true")
    a = p.parse_args(argv)
    if a.tiny:
        a.datasets, a.dofs, a.m, a.steps, a.subset, a.n_train = ["real"], [0], 10, 3, 100, 300
    return a


def main(argv=None) -> Path:
    a = parse_args(argv)
    info = machine_info()
    info["config"] = vars(a)
    info["code_version"] = code_version()
    info["python_executable"] = sys.executable
    out = Path(a.out)
    check_resumable(out, "peers", a, RESULT_SETTINGS)
    available = {}
    info["not_installed"] = {}
    for peer in a.peers:
        try:
            __import__(_IMPORTS[peer])
            available[peer] = True
        except Exception as exc:  # ImportError, or a broken binary stack
            available[peer] = False
            info["not_installed"][peer] = f"{type(exc).__name__}: {exc}"[:200]
            print(f"{peer}: not installed in {sys.executable} ({type(exc).__name__}: {exc})")
    print_machine(info)
    w = ResultWriter(out, "peers", info, FIELDS, resume=a.resume, key=KEY)

    def size(peer: str) -> int:
        return a.subset if peer == "sklearn-subset" else a.m

    todo = [(d, dof, peer) for d in a.datasets for dof in a.dofs for peer in a.peers
            if available[peer] and not w.done(dataset=f"sarcos-{d}", dof=dof, peer=peer,
                                              m=size(peer), steps=a.steps, seed=a.seed,
                                              status="ok")]
    cache: dict = {}
    for dname, dof, peer in (bar := tqdm(todo, desc="peers", unit="fit")):
        if dname not in cache:
            ds = load_sarcos(dname, root=a.data_root)
            check_dofs(a.dofs, ds.Y_train.shape[1], ds.name)
            if a.n_train:
                ds = ds.subsample_train(a.n_train, seed=a.seed)
            cache[dname] = (ds, ds.deduplicated())
        ds, dedup = cache[dname]
        bar.set_postfix_str(f"{dname} DoF {dof + 1} {peer}")

        def fit(ds=ds, dedup=dedup, dof=dof, peer=peer) -> dict[str, Any]:
            # same standardization and initial pseudo-inputs for every peer
            xm, xs = ds.X_train.mean(0), ds.X_train.std(0)
            y = ds.Y_train[:, dof]
            ym, ys = y.mean(), y.std()
            X = (ds.X_train - xm) / xs
            rng = np.random.default_rng(a.seed)
            Z = X[np.sort(rng.choice(X.shape[0], size=min(a.m, X.shape[0]), replace=False))]
            t0 = time.perf_counter()
            predict, version = PEERS[peer](X, (y - ym) / ys, Z, a.steps, a.subset, rng)
            fit_time = time.perf_counter() - t0
            t1 = time.perf_counter()
            pred = ym + ys * predict((ds.X_test - xm) / xs)
            predict_time = time.perf_counter() - t1
            pred_d = ym + ys * predict((dedup.X_test - xm) / xs)
            return {"fit_time": fit_time, "predict_time": predict_time,
                    "nmse": float(nmse(ds.Y_test[:, dof], pred)),
                    "nmse_dedup": float(nmse(dedup.Y_test[:, dof], pred_d)),
                    "version": version}

        fit_and_record(w, {"dataset": ds.name, "dof": dof, "peer": peer, "m": size(peer),
                           "steps": a.steps, "seed": a.seed}, fit, None,
                       f"{ds.name} DoF {dof + 1} {peer:15s}")
    w.flush_json()
    print(f"wrote {w.csv_path}, {w.json_path}")
    return out


if __name__ == "__main__":
    main()
