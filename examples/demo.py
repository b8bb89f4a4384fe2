"""``make demo``: the paper's method on data like the paper's, in about a minute.

The PR2 right arm in MuJoCo (:mod:`examples.pr2`): 7 joints, inputs
``[q, qd, qdd]`` (21), outputs the 7 joint torques, all as the PR2 sensing
model measures them (quantised encoders, filtered finite differences, logged
effort with noise). Training rows come from one set of smooth random motions;
the test rows come from *other* random motions (another seed), so the test
measures generalisation to new trajectories, not interpolation along the
training ones.

Three models with the same active-set size ``m`` per joint:

* **ME**: greedygp's DTC with the paper's maximum-error selection (eq. 10) and
  generalised EM;
* **random**: the same DTC and EM with random selection;
* **SoD** (subset of data, the peer-style baseline): scikit-learn's
  ``GaussianProcessRegressor`` (SE-ARD + white noise, its L-BFGS-B
  marginal-likelihood fit capped at 50 iterations) on ``m`` random training rows.

It prints the held-out NMSE per joint and the fit times and writes
``OUT/demo.png`` and ``OUT/demo.json``. The data are cached in ``OUT`` (the first
run collects them, about 15 s of simulation on an idle 2-core machine)::

    python -m examples.demo                 # 20,000 training rows, m = 200
    python -m examples.demo --tiny          # seconds (the test suite runs this)
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from greedygp.datasets import nmse

from .pr2.arm import JOINT_SHORT, build_arm
from .pr2.collect import Dataset, collect_cached
from .pr2.options import check_out_folder
from .pr2.sensing import SensingModel

METHODS = ("me", "random", "sod")
METHOD_LABELS = {
    "me": "DTC + maximum error (greedygp)",
    "random": "DTC + random selection (greedygp)",
    "sod": "subset-of-data GP (scikit-learn)",
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (defaults: 20,000 training rows, m = 200)."""
    p = argparse.ArgumentParser(prog="python -m examples.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/demo"), help="output folder")
    p.add_argument("--tiny", action="store_true", help="seconds: tiny data and model (tests)")
    p.add_argument("--n-train", type=int, default=None, help="training rows (default 20000)")
    p.add_argument("--n-test", type=int, default=None, help="test rows (default 3000)")
    p.add_argument("--n-active", type=int, default=None, help="m per joint (default 200)")
    p.add_argument("--n-em-iter", type=int, default=None, help="EM steps (default 2)")
    p.add_argument("--optimize-max-samples", "--m-step-max-samples",
                   dest="m_step_max_samples", type=int, default=2000,
                   help="rows per M-step (default 2000)")
    p.add_argument("--batch-size", type=int, default=16, help="points inserted per block")
    p.add_argument("--blas-threads", type=int, default=1, help="BLAS threads (default 1)")
    p.add_argument("--episode-s", type=float, default=10.0,
                   help="length of one random motion, s (default 10, as in examples.pr2)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    for name, tiny, full in (("n_train", 1500, 20000), ("n_test", 300, 3000),
                             ("n_active", 20, 200)):
        if getattr(a, name) is None:
            setattr(a, name, tiny if a.tiny else full)
    if a.n_em_iter is None:
        a.n_em_iter = 1 if a.tiny else 2
    for name in ("n_train", "n_test", "n_active", "batch_size", "m_step_max_samples",
                 "blas_threads"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be positive")
    if a.episode_s < 2.0:
        p.error("--episode-s must be at least 2 s (0.25 s are dropped at each end)")
    if a.n_em_iter < 0:
        p.error("--n-em-iter must be non-negative")
    if a.n_active > a.n_train:
        p.error("--n-active must not exceed --n-train")
    check_out_folder(p, a.out)
    return a


def _data(arm, out: Path, name: str, n: int, seed: int, sensing: SensingModel,
          episode_s: float) -> Dataset:
    """Collect ``n`` rows of random motions (seed ``seed``), or reuse the cached file."""
    path = out / f"{name}_seed{seed}_episode{episode_s:g}s.npz"
    ds, seconds = collect_cached(arm, path, n, seed=seed, sensing=sensing, episode_s=episode_s)
    if seconds is not None:
        print(f"  {name}: collected {n} rows in {seconds:.1f} s -> {path}")
    return ds


def _lbfgs(max_iter: int):
    """scikit-learn GPR optimiser: L-BFGS-B as its default, with an iteration cap."""
    from scipy.optimize import minimize

    def optimizer(objective, theta0, bounds):
        res = minimize(objective, theta0, jac=True, bounds=bounds, method="L-BFGS-B",
                       options={"maxiter": max_iter})
        return res.x, res.fun

    return optimizer


def fit_sod(X: np.ndarray, Y: np.ndarray, m: int, seed: int,
            max_iter: int = 50) -> tuple[object, float, float]:
    """Subset-of-data GP: one scikit-learn GPR per output on ``m`` random rows.

    Parameters
    ----------
    X : ndarray, shape (n, d)
    Y : ndarray, shape (n, k)
    m : int
        Rows in the subset.
    seed : int
    max_iter : int
        L-BFGS-B iterations of the marginal-likelihood fit per output
        (scikit-learn's default is 15000, which took minutes at m = 200 here;
        the demo's 50 keep it within the time of the DTC fits).

    Returns
    -------
    predict : callable
        ``X_test (n_test, d) -> (n_test, k)``.
    seconds, cpu_seconds : float
        Fit time, wall clock and this process's CPU time.
    """
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    t0 = time.perf_counter()
    c0 = time.process_time()
    rows = np.random.default_rng(seed).choice(len(X), size=m, replace=False)
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale[scale == 0] = 1.0
    Z = (X[rows] - mean) / scale
    d = X.shape[1]
    models = []
    for j in range(Y.shape[1]):
        # the same initial values as greedygp's: length scales sqrt(d) standard
        # deviations, noise half of the (normalised) variance
        kernel = (ConstantKernel(1.0, (1e-4, 1e3)) * RBF(np.full(d, np.sqrt(d)), (1e-3, 1e4))
                  + WhiteKernel(0.5, (1e-7, 10.0)))
        gpr = GaussianProcessRegressor(kernel, normalize_y=True, random_state=seed,
                                       optimizer=_lbfgs(max_iter))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # bound warnings of the optimiser
            gpr.fit(Z, Y[rows, j])
        models.append(gpr)
    seconds = time.perf_counter() - t0
    cpu_seconds = time.process_time() - c0

    def predict(X_test: np.ndarray) -> np.ndarray:
        Zt = (np.asarray(X_test) - mean) / scale
        return np.column_stack([g.predict(Zt) for g in models])

    return predict, seconds, cpu_seconds


def _plot(path: Path, results: dict, test: Dataset, preds: dict, m: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8),
                                   gridspec_kw={"width_ratios": [1.1, 1]})
    width = 0.8 / len(METHODS)
    for i, name in enumerate(METHODS):
        ax0.bar(np.arange(7) + (i - 1) * width, results[name]["nmse"], width,
                label=f"{METHOD_LABELS[name]}, {results[name]['fit_s']:.1f} s")
    ax0.set_yscale("log")
    ax0.set_xticks(np.arange(7), JOINT_SHORT, rotation=35, ha="right", fontsize=8)
    ax0.set_ylabel("held-out NMSE")
    ax0.set_title(f"PR2 inverse dynamics, new motions, m = {m} per joint", fontsize=9)
    ax0.legend(fontsize=7)
    # the torque of the joint where the methods differ most, over 10 s of one test motion
    spread = [max(results[n]["nmse"][j] for n in METHODS) /
              max(min(results[n]["nmse"][j] for n in METHODS), 1e-300) for j in range(7)]
    j = int(np.argmax(spread))
    first = test.episode == test.episode[0]
    t = np.arange(int(first.sum())) / 100.0
    ax1.plot(t, test.targets("measured")[first, j], "k-", lw=2.0, alpha=0.35, label="logged")
    for name, style in zip(METHODS, ("-", "--", ":"), strict=True):
        ax1.plot(t, preds[name][first, j], style, lw=1.1, label=name)
    ax1.set_xlabel("time in a test motion (s)")
    ax1.set_ylabel(f"{JOINT_SHORT[j]} torque (Nm)")
    ax1.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the demo; returns (and writes to ``OUT/demo.json``) its numbers."""
    a = parse_args(argv)
    import greedygp

    t_start = time.perf_counter()
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    print(f"greedygp {greedygp.__version__} demo: PR2 right arm (MuJoCo), 7 joints, "
          f"21 inputs [q, qd, qdd] -> 7 torques, as the PR2 sensing model measures them")
    arm = build_arm()
    sensing = SensingModel()
    train = _data(arm, out, "train", a.n_train, a.seed, sensing, a.episode_s)
    test = _data(arm, out, "test", a.n_test, a.seed + 1000, sensing, a.episode_s)
    X, Y = train.inputs("measured"), train.targets("measured")
    Xt, Yt = test.inputs("measured"), test.targets("measured")
    print(f"  {len(X)} training rows from {len(np.unique(train.episode))} random motions "
          f"of {a.episode_s:g} s; {len(Xt)} test rows from other motions "
          f"({len(np.unique(test.episode))})")
    print(f"  m = {a.n_active} per joint; DTC: {a.n_em_iter} EM steps (M-steps on "
          f"{min(a.m_step_max_samples, len(X))} rows), blocks of {a.batch_size}; "
          "SoD: scikit-learn's L-BFGS-B (<= 50 iterations) on m random rows")

    results: dict = {}
    preds: dict = {}
    for criterion in ("me", "random"):
        model = greedygp.SparseGPRegressor(
            n_active=a.n_active, criterion=criterion, batch_size=a.batch_size,
            n_em_iter=a.n_em_iter, optimize_max_samples=a.m_step_max_samples,
            blas_threads=a.blas_threads, random_state=a.seed,
        )
        t0, c0 = time.perf_counter(), time.process_time()
        model.fit(X, Y)
        results[criterion] = {"fit_s": time.perf_counter() - t0,
                              "fit_cpu_s": time.process_time() - c0}
        preds[criterion] = model.predict(Xt)
    # the baseline under the same BLAS thread limit as the DTC fits (blas_threads)
    with threadpool_limits(a.blas_threads):
        sod_predict, sod_s, sod_cpu = fit_sod(X, Y, a.n_active, a.seed)
        preds["sod"] = sod_predict(Xt)
    results["sod"] = {"fit_s": sod_s, "fit_cpu_s": sod_cpu}
    for name in METHODS:
        results[name]["nmse"] = nmse(Yt, preds[name]).tolist()

    print(f"\n  held-out NMSE (lower is better), m = {a.n_active}")
    print(f"  {'joint':<16}" + "".join(f"{n:>10}" for n in METHODS))
    for j in range(7):
        print(f"  {JOINT_SHORT[j]:<16}" + "".join(f"{results[n]['nmse'][j]:>10.4f}"
                                                  for n in METHODS))
    means = {n: float(np.mean(results[n]["nmse"])) for n in METHODS}
    print(f"  {'mean':<16}" + "".join(f"{means[n]:>10.4f}" for n in METHODS))
    print(f"  {'fit time (s)':<16}" + "".join(f"{results[n]['fit_s']:>10.1f}" for n in METHODS))
    print(f"  {'  CPU time (s)':<16}"
          + "".join(f"{results[n]['fit_cpu_s']:>10.1f}" for n in METHODS))
    wins = sum(results["me"]["nmse"][j] < results["random"]["nmse"][j] for j in range(7))
    print(f"\n  ME is more accurate than random on {wins} of 7 joints; mean NMSE ME / random "
          f"= {means['me'] / means['random']:.2f}, ME / SoD = {means['me'] / means['sod']:.2f}")
    _plot(out / "demo.png", results, test, preds, a.n_active)
    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "results": results, "mean_nmse": means,
               "wall_time_s": time.perf_counter() - t_start}
    (out / "demo.json").write_text(json.dumps(summary, indent=1))
    print(f"  plot: {out / 'demo.png'}; total {summary['wall_time_s']:.0f} s "
          f"({time.process_time():.0f} s CPU)")
    return summary


if __name__ == "__main__":
    main()
