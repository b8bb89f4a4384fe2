"""Paper Fig. 2: NMSE and learning time vs. m on the first DoF of real SARCOS.

Methods: DTC with ME, IG, CS, SB and random selection (generalized EM, 10 M-steps),
and FITC with ``150 + m/4`` optimizer steps. Methods that depend on the seed
(random, SB, FITC) are repeated over ``--seeds`` seeds (``--method-seeds`` sets it
per method); the others run once.

    python benchmarks/paper_fig2.py --paper         # exactly the paper's grid (resumes)
    python benchmarks/paper_fig2.py --tiny          # CI smoke run (seconds)
    python benchmarks/paper_fig2.py --m 200 500 1000 --seeds 3 --methods me random fitc

``--paper`` is Sec. IV-A: m = 200, 400, ..., 2000; ME, IG, CS, SB, random and FITC
at every m; random averaged over 10 seeds, SB and FITC one run each; B = 1; DTC
M-steps and FITC optimisation (150 + m/4 steps) on all training rows. It writes to
``results/fig2-paper`` unless ``--out`` says otherwise, and always resumes.

Writes ``<out>/fig2.csv`` (one row per (method, m, seed), appended the moment the fit
finishes, so an interrupted run loses at most the fit in progress), ``<out>/fig2.json``
(machine, code version, configuration and rows) and ``<out>/fig2.png`` (panels a: NMSE
vs m, b: time vs m, c: time vs NMSE). ``--resume`` skips every (method, m, seed) that
already has an ``ok`` row and retries those that failed; it refuses to add to a CSV
written with a different configuration. Each fit logs its NLL + gradient evaluations in
``<out>/checkpoints/<method>_m<m>_seed<seed>/`` (:mod:`greedygp.checkpoint`), removed
once its row is written, so with ``--resume`` the fit in progress when a run was
interrupted continues from its last logged evaluation and writes the row an
uninterrupted fit writes (``fit_time``: this session's seconds plus those of the
replayed evaluations; ``fig2.json`` adds ``resumed``, ``session_fit_time``,
``replayed_evaluations``, ``replayed_seconds``).

Several processes can share one grid: started with the same command (the same
``--out``, and ``--resume``, which ``--paper`` implies: a process started without it
empties the CSV the others append to), each claims a fit (an ``flock`` on
``<out>/claims/<fit>.lock``, released when the process ends, however it ends) and skips
the fits another process holds or has finished, so one process per core works through
the grid with no fit run twice::

    OPENBLAS_NUM_THREADS=1 python benchmarks/paper_fig2.py --paper &
    OPENBLAS_NUM_THREADS=1 python benchmarks/paper_fig2.py --paper; wait
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check_dofs, dof_index  # noqa: E402
from _paper_common import (  # noqa: E402
    RANDOM_METHODS,
    ResultWriter,
    checkpointed_fit_and_score,
    code_version,
    fit_and_record,
    group_stats,
    job_claim,
    machine_info,
    make_estimator,
    print_machine,
    read_csv,
)
from _paper_common import check_resumable as _check_resumable  # noqa: E402
from tqdm import tqdm  # noqa: E402

from greedygp.datasets import load_sarcos  # noqa: E402

FIELDS = ["method", "m", "seed", "fit_time", "predict_time", "nmse", "nmse_dedup", "status"]
#: settings that change the numbers; a resumed run must use the same ones
RESULT_SETTINGS = ("dataset", "dof", "n_em_iter", "fitc_steps", "fitc_opt_samples",
                   "batch_size", "m_step_max_samples", "n_train")
PAPER_SEEDS = {"random": 10, "sb": 1, "fitc": 1}
LABELS = {"dtc-me": "DTC+ME", "dtc-ig": "DTC+IG", "dtc-cs": "DTC+CS", "dtc-sb": "DTC+SB",
          "dtc-random": "DTC+random", "fitc": "FITC"}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--m", type=int, nargs="+", default=list(range(200, 2001, 200)))
    p.add_argument("--methods", nargs="+", default=["me", "ig", "cs", "sb", "random", "fitc"],
                   help="DTC criteria (me ig cs sb random variance) and/or fitc")
    p.add_argument("--seeds", type=int, default=10, help="repeats of the seed-dependent methods")
    p.add_argument("--method-seeds", nargs="+", default=[], metavar="METHOD=N",
                   help="repeats for one method, e.g. random=10 sb=1 (overrides --seeds)")
    p.add_argument("--dof", type=dof_index, default=0, help="0-based")
    p.add_argument("--dataset", default="real", choices=["real", "sl"])
    p.add_argument("--n-em-iter", type=int, default=10)
    p.add_argument("--fitc-steps", type=int, default=None, help="default 150 + m/4 (paper)")
    p.add_argument("--fitc-m-max", type=int, default=None, help="skip FITC above this m")
    p.add_argument("--fitc-opt-samples", type=int, default=None,
                   help="optimize FITC on this many rows (default: all, as in the paper)")
    p.add_argument("--batch-size", type=int, default=1,
                   help="DTC points inserted per block (1: the paper)")
    p.add_argument("--optimize-max-samples", "--m-step-max-samples",
                   dest="m_step_max_samples", type=int, default=None)
    p.add_argument("--n-train", type=int, default=None, help="random training subset")
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default="results/fig2")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--plot-only", action="store_true",
                   help="only redraw fig2.png from the CSV already in --out")
    p.add_argument("--first", nargs="+", default=[], metavar="METHOD",
                   help="run the fits of these methods (names as in --methods) before the "
                        "others, e.g. fitc: its fits are the longest, and one that a session's "
                        "end interrupts resumes only where its checkpoint survives; the order "
                        "changes no number")
    p.add_argument("--tiny", action="store_true", help="CI configuration")
    p.add_argument("--paper", action="store_true",
                   help="the paper's full grid (see above); implies --resume")
    a = p.parse_args(argv)
    if a.tiny and a.paper:
        p.error("--tiny and --paper are two different configurations; pick one")
    unknown = sorted(set(a.first) - set(a.methods) - {"me", "ig", "cs", "sb", "random", "fitc"})
    if unknown:
        p.error(f"--first {' '.join(unknown)}: not a method (names as in --methods)")
    a.seeds_by_method = {}
    for item in a.method_seeds:
        name, _, count = item.partition("=")
        if not count.isdigit() or int(count) < 1:
            p.error(f"--method-seeds wants METHOD=N with N >= 1, got {item!r}")
        a.seeds_by_method[name] = int(count)
    if a.tiny:
        a.m, a.methods, a.seeds, a.n_train = [10, 20], ["me", "random", "sb", "fitc"], 2, 250
        a.n_em_iter, a.fitc_steps = 2, 5
    if a.paper:
        a.m, a.methods = list(range(200, 2001, 200)), ["me", "ig", "cs", "sb", "random", "fitc"]
        a.seeds_by_method, a.batch_size, a.n_em_iter = dict(PAPER_SEEDS), 1, 10
        a.fitc_steps = a.fitc_m_max = a.fitc_opt_samples = a.m_step_max_samples = None
        a.n_train, a.resume = None, True
        if a.out == p.get_default("out"):
            a.out = "results/fig2-paper"
    return a


def check_resumable(out: Path, a: argparse.Namespace) -> None:
    """Refuse to resume into results that were produced with other settings."""
    _check_resumable(out, "fig2", a, RESULT_SETTINGS)


def jobs(a: argparse.Namespace) -> list[tuple[str, int, int]]:
    out = []
    for m in a.m:
        for name in a.methods:
            method = "fitc" if name == "fitc" else f"dtc-{name}"
            if method == "fitc" and a.fitc_m_max is not None and m > a.fitc_m_max:
                continue
            count = a.seeds_by_method.get(name, a.seeds if name in RANDOM_METHODS else 1)
            seeds = range(count) if name in RANDOM_METHODS else range(1)
            out += [(method, m, s) for s in seeds]
    # --first: those methods' fits first, each group in the grid's order (a stable sort)
    first = {"fitc" if name == "fitc" else f"dtc-{name}" for name in a.first}
    return sorted(out, key=lambda job: job[0] not in first)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.3))
    nm = group_stats(rows, ("method", "m"), "nmse")
    tm = group_stats(rows, ("method", "m"), "fit_time")
    for method in sorted({r["method"] for r in rows}):
        ms = sorted(m for (meth, m) in nm if meth == method)
        if not ms:
            continue
        e = np.array([nm[(method, m)][0] for m in ms])
        es = np.array([nm[(method, m)][1] for m in ms])
        t = np.array([tm[(method, m)][0] for m in ms])
        ts = np.array([tm[(method, m)][1] for m in ms])
        lab = LABELS.get(method, method)
        ax[0].errorbar(ms, e, yerr=es, marker="o", ms=3, capsize=2, label=lab)
        ax[1].errorbar(ms, t, yerr=ts, marker="o", ms=3, capsize=2, label=lab)
        ax[2].plot(e, t, marker="o", ms=3, label=lab)
    ax[0].set(xlabel="m", ylabel="NMSE (test)", yscale="log", title="(a) NMSE vs. m")
    ax[1].set(xlabel="m", ylabel="complete learning time [s]", yscale="log",
              title="(b) learning time vs. m")
    ax[2].set(xlabel="NMSE (test)", ylabel="complete learning time [s]", xscale="log",
              yscale="log", title="(c) time vs. NMSE")
    for x in ax:
        x.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _run_one(w: ResultWriter, method: str, m: int, seed: int, cfg: dict, ds, dedup,
             a: argparse.Namespace, checkpoint: Path) -> None:
    """Fit and score one (method, m, seed), append its row (a failure is a row too)."""
    fit_and_record(
        w, {"method": method, "m": m, "seed": seed},
        lambda: checkpointed_fit_and_score(make_estimator(method, m, seed, cfg), ds, a.dof,
                                           dedup, checkpoint, a.resume),
        checkpoint, f"{method:11s} m={m:5d} seed={seed}")


def main(argv=None) -> Path:
    a = parse_args(argv)
    if a.plot_only:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = [r for r in read_csv(out / "fig2.csv") if r.get("status") == "ok"]
        plot(rows, out / "fig2.png", f"sarcos-{a.dataset} DoF {a.dof + 1} (from {out}/fig2.csv)")
        print(f"wrote {out / 'fig2.png'}")
        return out
    info = machine_info()
    info["config"] = vars(a)
    info["code_version"] = code_version()
    print_machine(info)
    out = Path(a.out)
    check_resumable(out, a)
    ds = load_sarcos(a.dataset, root=a.data_root)
    check_dofs(a.dof, ds.Y_train.shape[1], ds.name)
    if a.n_train:
        ds = ds.subsample_train(a.n_train)
    dedup = ds.deduplicated()
    print(f"{ds.name}: n={ds.X_train.shape[0]}, test={ds.X_test.shape[0]}, "
          f"dedup test={dedup.X_test.shape[0]}, DoF {a.dof + 1}", flush=True)
    w = ResultWriter(out, "fig2", info, FIELDS, resume=a.resume, key=("method", "m", "seed"))
    cfg = {"n_em_iter": a.n_em_iter, "fitc_steps": a.fitc_steps,
           "fitc_opt_samples": a.fitc_opt_samples, "m_step_max_samples": a.m_step_max_samples,
           "batch_size": a.batch_size}
    todo = [j for j in jobs(a)
            if not w.done(method=j[0], m=float(j[1]), seed=float(j[2]), status="ok")]
    print(f"{len(todo)} of {len(jobs(a))} fits to run (code {info['code_version']})", flush=True)
    bar = tqdm(todo, desc="fig2", unit="fit")
    for method, m, seed in bar:
        bar.set_postfix_str(f"{method} m={m} seed={seed}")
        name = f"{method}_m{m}_seed{seed}"
        # several processes may share this job list (the same --out): each claims a fit
        # before it runs it, and skips fits that another process holds or has finished
        with job_claim(out / "claims" / f"{name}.lock") as mine:
            if not mine:
                tqdm.write(f"{method:11s} m={m:5d} seed={seed}: run by another process")
                continue
            w.refresh()
            if w.done(method=method, m=float(m), seed=float(seed), status="ok"):
                continue
            _run_one(w, method, m, seed, cfg, ds, dedup, a, out / "checkpoints" / name)
    w.refresh()
    w.flush_json()
    ok = [r for r in w.rows if r.get("status") == "ok"]
    plot(ok, out / "fig2.png", f"{ds.name} DoF {a.dof + 1}, n={ds.X_train.shape[0]}; "
         f"{info.get('cpu_model', '')}, {info['cpu_count']} cores")
    print(f"wrote {w.csv_path}, {w.json_path}, {out / 'fig2.png'}")
    return out


if __name__ == "__main__":
    main()
