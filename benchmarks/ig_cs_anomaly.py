"""Why IG and CS gain little from m = 1000 to m = 2000 in Fig. 2 (issue 12, item 4).

Four experiments on real SARCOS (DoF 1 and one more), each fit in the Fig. 2
configuration (B = 1, 10 EM steps, M-steps on the active points plus random rows,
3,000 rows in all, seed 0) unless said otherwise:

``em``
    ME, IG, CS and random at m = 1000 and 2000 with EM: NMSE, the learned
    hyperparameters, the NLL trace, and the DTC NLL of the final model on all n rows.
``fixed``
    No EM: every criterion selects m = 2000 points under the hyperparameters that
    one EM run ended with (ME's and IG's), so selection and hyperparameters are
    separated.
``msub``
    IG and ME with EM whose M-steps see more rows (``--msub-rows``), to test whether
    the row subset of the M-step is what separates the criteria.
``scores``
    At an m = 2000 active set, the state's ``c``, ``p``, ``u2`` and the IG/CS scores
    against the same quantities recomputed from scratch (one dense factorisation of
    ``K_I``, then ``V``, ``M``, ``b`` directly), and against a rebuild in blocks; how
    many candidates sit near the duplicate threshold; and whether the argmax agrees.

Each result is written to ``<out>/<experiment>/<key>.json`` as soon as it is done, and
a rerun skips results already there, so the script can be stopped and restarted.
``--report`` prints the Markdown tables of docs/results.md from those files.

    OPENBLAS_NUM_THREADS=1 python benchmarks/ig_cs_anomaly.py --out results/ig_cs_anomaly
    python benchmarks/ig_cs_anomaly.py --out results/ig_cs_anomaly --report
    python benchmarks/ig_cs_anomaly.py --tiny --out /tmp/anomaly-tiny     # seconds
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check_dofs, dof_index  # noqa: E402
from _paper_common import machine_info, print_machine  # noqa: E402

from greedygp import SparseGPRegressor  # noqa: E402
from greedygp._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower  # noqa: E402
from greedygp.base import standardize_columns  # noqa: E402
from greedygp.criteria import Selector, cs_score, ig_score  # noqa: E402
from greedygp.datasets import Dataset, load_sarcos, nmse  # noqa: E402
from greedygp.dtc import DTCState, negative_log_likelihood  # noqa: E402
from greedygp.em import grow, rebuild  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402

CRITERIA = ("me", "ig", "cs", "random")
EXPERIMENTS = ("em", "fixed", "msub", "scores")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS), choices=EXPERIMENTS)
    p.add_argument("--dofs", type=dof_index, nargs="+", default=[0, 1],
                   help="0-based output columns")
    p.add_argument("--dataset", default="real", choices=["real", "sl"])
    p.add_argument("--m", type=int, nargs="+", default=[1000, 2000])
    p.add_argument("--criteria", nargs="+", default=list(CRITERIA))
    p.add_argument("--fixed-from", nargs="+", default=["me", "ig"],
                   help="criteria whose EM hyperparameters (at the largest m) the fixed runs use")
    p.add_argument("--optimize-max-samples", "--m-step-max-samples",
                   dest="m_step_max_samples", type=int, default=3000, help="as in Fig. 2")
    p.add_argument("--msub-rows", type=int, nargs="+", default=[8000],
                   help="M-step rows for the msub experiment (0: all rows)")
    p.add_argument("--n-em-iter", type=int, default=10)
    p.add_argument("--n-train", type=int, default=None)
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default="results/ig_cs_anomaly")
    p.add_argument("--tag", default="",
                   help="suffix for the em keys, e.g. the code version a rerun tests")
    p.add_argument("--report", action="store_true", help="only print the tables")
    p.add_argument("--tiny", action="store_true", help="smoke configuration (seconds)")
    a = p.parse_args(argv)
    if a.tiny:
        a.m, a.n_train, a.dofs, a.n_em_iter = [20, 40], 300, [0], 2
        a.m_step_max_samples, a.msub_rows = 100, [0]
    return a


# ------------------------------------------------------------------- records
def record_path(out: Path, experiment: str, key: str) -> Path:
    return out / experiment / f"{key}.json"


def load_record(out: Path, experiment: str, key: str) -> dict[str, Any] | None:
    path = record_path(out, experiment, key)
    return json.loads(path.read_text()) if path.is_file() else None


def save_record(out: Path, experiment: str, key: str, record: dict[str, Any]) -> None:
    path = record_path(out, experiment, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=float))
    tmp.replace(path)  # atomic: a killed run never leaves half a record


def hyp_summary(hyp: Hyperparameters) -> dict[str, Any]:
    """Standardised-unit hyperparameters as plain lists (JSON)."""
    return {
        "theta": hyp.to_vector().tolist(),
        "lengthscale": hyp.lengthscale.tolist(),
        "signal_var": hyp.signal_var,
        "noise_var": hyp.noise_var,
    }


def code_version() -> str:
    """``git describe --dirty`` of the checkout (records which engine produced a number)."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"],
                              capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ------------------------------------------------------------------ fitting
class Problem:
    """One output column, standardised as SparseGPRegressor does it."""

    def __init__(self, ds: Dataset, dof: int):
        self.ds, self.dof = ds, dof
        self.x_mean, self.x_scale = standardize_columns(ds.X_train)
        y = ds.Y_train[:, dof]
        self.y_mean, self.y_scale = float(y.mean()), float(y.std())
        self.Z = (ds.X_train - self.x_mean) / self.x_scale
        self.y = (y - self.y_mean) / self.y_scale
        self.dedup = ds.deduplicated()

    def scores(self, est: SparseGPRegressor) -> dict[str, float]:
        ds, d = self.ds, self.dof
        return {
            "nmse": float(nmse(ds.Y_test[:, d], est.predict(ds.X_test))),
            "nmse_dedup": float(nmse(self.dedup.Y_test[:, d], est.predict(self.dedup.X_test))),
        }

    def full_nll(self, theta: np.ndarray, active: np.ndarray) -> float:
        """DTC NLL (standardised units) of the final model on all n training rows."""
        return negative_log_likelihood(theta, self.Z, self.y, active)[0]


def fit_record(problem: Problem, criterion: str, m: int, *, n_em_iter: int,
               m_step_max_samples: int | None, hyp: Hyperparameters | None = None,
               seed: int = 0) -> dict[str, Any]:
    """Fit, score and summarise one SparseGPRegressor (B = 1, as in Fig. 2)."""
    kwargs: dict[str, Any] = {}
    if hyp is not None:  # the caller's units, as SparseGPRegressor expects them
        kwargs = {"lengthscale": hyp.lengthscale * problem.x_scale,
                  "signal_var": hyp.signal_var * problem.y_scale**2,
                  "noise_var": hyp.noise_var * problem.y_scale**2}
    est = SparseGPRegressor(n_active=m, criterion=criterion, batch_size=1, n_em_iter=n_em_iter,
                            optimize_max_samples=m_step_max_samples, random_state=seed, **kwargs)
    t0 = time.perf_counter()
    est.fit(problem.ds.X_train, problem.ds.Y_train[:, problem.dof])
    fit_time = time.perf_counter() - t0
    final = est.predictors_[0].hyperparameters
    active = est.active_set_[0]
    return {
        "code_version": code_version(),
        "criterion": criterion, "m": m, "dof": problem.dof, "n_em_iter": n_em_iter,
        "m_step_max_samples": m_step_max_samples, "seed": seed, "fit_time": fit_time,
        **problem.scores(est),
        "hyperparameters": hyp_summary(final),
        "nll_trace": est.nll_trace_[0],
        "nll_all_rows": problem.full_nll(final.to_vector(), active),
        "n_active": int(active.size),
        "active_set": active.tolist(),
    }


# ------------------------------------------------------- the score check
def dense_quantities(Z: np.ndarray, y: np.ndarray, hyp: Hyperparameters,
                     active: np.ndarray) -> dict[str, np.ndarray]:
    """``c``, ``p``, ``u2`` [n] from one factorisation of ``K_I`` and ``M`` (no updates)."""
    kernel = hyp.kernel()
    sn2 = hyp.noise_var
    Z_I = kernel.scale(Z[active])
    L, _ = jittered_cholesky(kernel.evaluate_scaled(Z_I, Z_I))
    V = solve_lower(L, kernel.evaluate_scaled(Z_I, kernel.scale(Z)))  # [m, n]
    L_M, _ = jittered_cholesky(sn2 * np.eye(active.size) + V @ V.T)
    W = solve_lower(L_M, V)  # [m, n]
    b = solve_lower(L_M, V @ y)
    c = V.T @ solve_upper_from_lower(L_M, b)
    p = kernel.diag(Z) - np.einsum("ij,ij->j", V, V)
    p[active] = 0.0
    return {"c": c, "p": p, "u2": np.einsum("ij,ij->j", W, W)}


def criterion_scores(criterion: str, r: np.ndarray, p: np.ndarray, u2: np.ndarray,
                     sn2: float) -> np.ndarray:
    p = np.maximum(p, 0.0)
    if criterion == "ig":
        return ig_score(r, p, u2, sn2)
    return cs_score(r, p, p + sn2 * u2, sn2)


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def score_check(problem: Problem, criterion: str, hyp: Hyperparameters, m: int,
                seed: int = 0) -> dict[str, Any]:
    """Grow ``m`` points one at a time by ``criterion``; compare the state with from-scratch."""
    Z, y, sn2 = problem.Z, problem.y, hyp.noise_var
    state = DTCState(Z, y, hyp, m)
    selector = Selector(criterion, rng=np.random.default_rng(seed))
    grow(state, selector, m, 1)
    active = state.active_set.copy()
    cand = np.flatnonzero(state.candidate_mask())
    incremental = {"c": state.c.copy(), "p": state.p.copy(), "u2": state.u2.copy()}
    dense = dense_quantities(Z, y, hyp, active)
    rebuilt = rebuild(state, hyp)  # the EM rebuild: same points, blocks of 256
    blocks = {"c": rebuilt.c.copy(), "p": rebuilt.p.copy(), "u2": rebuilt.u2.copy()}
    out: dict[str, Any] = {"criterion": criterion, "m": m, "dof": problem.dof,
                           "n_candidates": int(cand.size), "noise_var": sn2}
    for name, q in (("incremental", incremental), ("rebuilt", blocks)):
        for field in ("c", "p", "u2"):
            out[f"{name}_vs_dense_{field}"] = relative_error(q[field][cand], dense[field][cand])
        score = {}
        for crit in ("ig", "cs"):
            s_here = criterion_scores(crit, y[cand] - q["c"][cand], q["p"][cand],
                                      q["u2"][cand], sn2)
            s_dense = criterion_scores(crit, y[cand] - dense["c"][cand], dense["p"][cand],
                                       dense["u2"][cand], sn2)
            top_here = set(np.argsort(-s_here)[:10].tolist())
            top_dense = set(np.argsort(-s_dense)[:10].tolist())
            score[crit] = {
                "max_relative_error": relative_error(s_here, s_dense),
                "argmax_agrees": bool(np.argmax(s_here) == np.argmax(s_dense)),
                "top10_overlap": len(top_here & top_dense),
            }
        out[f"{name}_scores"] = score
    p_dense = dense["p"][cand]
    threshold = state.variance_threshold
    out["p_quantiles"] = np.quantile(p_dense, [0.0, 0.01, 0.5, 0.99, 1.0]).tolist()
    out["n_below_10x_threshold"] = int(np.sum(p_dense < 10.0 * threshold))
    out["n_dropped_as_duplicates"] = int(np.sum(~state.available) - m)
    r = y[cand] - dense["c"][cand]
    for crit in ("ig", "cs"):
        s = criterion_scores(crit, r, p_dense, dense["u2"][cand], sn2)
        order = np.argsort(-s)
        out[f"{crit}_top_scores"] = s[order[:5]].tolist()
        out[f"{crit}_ties_at_top"] = int(np.sum(s == s[order[0]]))
    return out


# ------------------------------------------------------------------ driver
def em_key(criterion: str, m: int, dof: int, rows: int | None, default_rows: int | None) -> str:
    """``dof1-ig-m2000``; a suffix ``-rows8000`` / ``-rowsall`` for other M-step subsets."""
    suffix = "" if rows == default_rows else f"-rows{rows or 'all'}"
    return f"dof{dof + 1}-{criterion}-m{m}{suffix}"


def run(a: argparse.Namespace) -> None:
    out = Path(a.out)
    info = machine_info()
    info["config"] = vars(a)
    print_machine(info)
    out.mkdir(parents=True, exist_ok=True)
    (out / "machine.json").write_text(json.dumps(info, indent=1, default=float))
    ds = load_sarcos(a.dataset, root=a.data_root)
    check_dofs(a.dofs, ds.Y_train.shape[1], ds.name)
    if a.n_train:
        ds = ds.subsample_train(a.n_train)
    for dof in a.dofs:
        run_dof(a, out, Problem(ds, dof), first=dof == a.dofs[0])


def run_dof(a: argparse.Namespace, out: Path, problem: Problem, first: bool) -> None:
    """Every requested experiment for one output column, skipping finished records."""
    dof, m_top = problem.dof, max(a.m)

    def once(experiment: str, key: str, make) -> dict[str, Any]:
        record = load_record(out, experiment, key)
        if record is None:
            t0 = time.perf_counter()
            record = make()
            record["wall_s"] = time.perf_counter() - t0
            save_record(out, experiment, key, record)
            print(f"{experiment}/{key}: " + ", ".join(
                f"{k}={record[k]:.4g}" for k in ("nmse", "fit_time", "wall_s")
                if isinstance(record.get(k), float)), flush=True)
        return record

    def em(criterion: str, m: int, rows: int | None = a.m_step_max_samples) -> dict[str, Any]:
        key = em_key(criterion, m, dof, rows, a.m_step_max_samples) + (
            f"-{a.tag}" if a.tag else "")
        return once("em", key, lambda: fit_record(
            problem, criterion, m, n_em_iter=a.n_em_iter, m_step_max_samples=rows))

    if "em" in a.experiments:
        # the largest m first: that is where the anomaly is
        for m in sorted(a.m, reverse=True):
            for criterion in a.criteria:
                em(criterion, m)
    if "fixed" in a.experiments:
        for source in a.fixed_from:
            hyp = Hyperparameters.from_vector(
                np.array(em(source, m_top)["hyperparameters"]["theta"]))
            for criterion in a.criteria:
                once("fixed", f"dof{dof + 1}-{criterion}-m{m_top}-hyp-{source}",
                     lambda c=criterion, h=hyp: fit_record(
                         problem, c, m_top, n_em_iter=0, m_step_max_samples=None, hyp=h))
    if "msub" in a.experiments:
        for rows in a.msub_rows:
            for criterion in ("ig", "me"):
                em(criterion, m_top, rows or None)
    if "scores" in a.experiments and first:
        hyp = Hyperparameters.from_vector(np.array(em("me", m_top)["hyperparameters"]["theta"]))
        for criterion in ("ig", "cs"):
            once("scores", f"dof{dof + 1}-{criterion}-m{m_top}-hyp-me",
                 lambda c=criterion: score_check(problem, c, hyp, m_top))


# ------------------------------------------------------------------ report
def _records(out: Path, experiment: str) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / experiment).glob("*.json"))]


def _fmt_hyp(h: dict[str, Any]) -> str:
    ell = np.array(h["lengthscale"])
    return (f"{np.exp(np.mean(np.log(ell))):.3g} [{ell.min():.2g}, {ell.max():.2g}] | "
            f"{h['signal_var']:.3g} | {h['noise_var']:.3g}")


def report(out: Path) -> None:
    rows = _records(out, "em")
    if rows:
        print("| DoF | criterion | m | M-step rows | NMSE | NLL trace (first → last) | "
              "NLL, all rows | ell geo-mean [min, max] | sf2 | sn2 | fit [s] |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in sorted(rows, key=lambda r: (r["dof"], r["m"], str(r["m_step_max_samples"]),
                                             r["criterion"])):
            trace = r["nll_trace"]
            print(f"| {r['dof'] + 1} | {r['criterion']} | {r['m']} | "
                  f"{r['m_step_max_samples'] or 'all'} | {r['nmse']:.4g} | "
                  f"{trace[0]:.0f} → {trace[-1]:.0f} | {r['nll_all_rows']:.0f} | "
                  f"{_fmt_hyp(r['hyperparameters'])} | {r['fit_time']:.0f} |")
    rows = _records(out, "fixed")
    if rows:
        print("\n| DoF | criterion | m | hyperparameters from | NMSE | NMSE dedup | "
              "NLL, all rows | fit [s] |")
        print("|---|---|---|---|---|---|---|---|")
        for path in sorted((out / "fixed").glob("*.json")):
            r = json.loads(path.read_text())
            source = path.stem.rsplit("-hyp-", 1)[1]
            print(f"| {r['dof'] + 1} | {r['criterion']} | {r['m']} | EM with {source} | "
                  f"{r['nmse']:.4g} | {r['nmse_dedup']:.4g} | {r['nll_all_rows']:.0f} | "
                  f"{r['fit_time']:.0f} |")
    for r in _records(out, "scores"):
        print(f"\nscore check, {r['criterion']} at m = {r['m']} (DoF {r['dof'] + 1}), "
              f"{r['n_candidates']} candidates, sn2 = {r['noise_var']:.3g}:")
        for name in ("incremental", "rebuilt"):
            errs = ", ".join(f"{f} {r[f'{name}_vs_dense_{f}']:.2g}" for f in ("c", "p", "u2"))
            sc = r[f"{name}_scores"]
            print(f"  {name} vs dense: max rel. error {errs}; scores: " + "; ".join(
                f"{c} {sc[c]['max_relative_error']:.2g} (argmax agrees {sc[c]['argmax_agrees']},"
                f" top-10 overlap {sc[c]['top10_overlap']})" for c in ("ig", "cs")))
        print("  p quantiles (0, 1, 50, 99, 100 %): "
              + ", ".join(f"{q:.3g}" for q in r["p_quantiles"])
              + f"; below 10x the duplicate threshold: {r['n_below_10x_threshold']}; "
              f"dropped as duplicates: {r['n_dropped_as_duplicates']}")
        for c in ("ig", "cs"):
            print(f"  {c} top scores " + ", ".join(f"{v:.4g}" for v in r[f"{c}_top_scores"])
                  + f" (ties at the top: {r[f'{c}_ties_at_top']})")


def main(argv: list[str] | None = None) -> None:
    a = parse_args(argv)
    if not a.report:
        run(a)
    report(Path(a.out))


if __name__ == "__main__":
    main()
