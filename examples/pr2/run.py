"""The whole PR2 experiment (paper Sec. IV-B) from one command.

Full scale (the paper's numbers; the defaults)::

    python -m examples.pr2.run                 # writes results/pr2/

Smoke run of every stage at tiny scale (CI)::

    python -m examples.pr2.run --tiny --out /tmp/pr2-tiny

Stages: build the arm from the URDF; collect training and held-out test data
with the PR2 sensing model (measured signals beside the simulator truth; cached
in ``--out``); fit one DTC+ME model per joint on the measured signals and,
for comparison, one on the simulator truth (with ``--prior-mean``, also each
with the nominal rigid-body model as prior mean); NMSE per joint against the
measured torques and against the true inverse dynamics, beside the nominal
rigid-body model; tracking of circle / figure-eight / star at 100 Hz and 1 kHz
with the learned controllers and three references; pushes at the tool; CSV and
PNG outputs.

An interrupted run resumes when the same command is run again: each joint's model
is saved in ``OUT/joints*/`` as soon as it is fitted and read back, and the joint in
progress continues from its evaluation log
(:func:`examples.pr2.learn.fit_inverse_dynamics`, :mod:`greedygp.checkpoint`). With
``--blas-threads`` set, the resumed joint equals an uninterrupted fit bit for bit;
with the default, a different thread count after the restart can round differently,
and the joint then evaluates for real from the first evaluation that differs.

The joints are independent, so one machine's cores can fit them at once: start one
process per core with disjoint ``--fit-joints`` (each fits its joints into
``OUT/joints*/`` and stops), then the same command without ``--fit-joints`` reads the
seven models back and runs the rest::

    python -m examples.pr2.run --blas-threads 1 --fit-joints 0 2 4 6 &
    python -m examples.pr2.run --blas-threads 1 --fit-joints 1 3 5; wait
    python -m examples.pr2.run --blas-threads 1
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from greedygp._machine import machine_info as _machine_info
from greedygp.datasets import nmse

from .arm import ARM_JOINTS, JOINT_SHORT, Pr2Arm, build_arm, nominal_arm
from .collect import SIGNALS, Dataset, collect_cached
from .control import (
    HIGH_FACTOR,
    LOW_KD,
    LOW_KP,
    Feedforward,
    InverseDynamicsFeedforward,
    Push,
    TrackingResult,
    run_tracking,
    steps_per_cycle,
)
from .learn import GPFeedforward, RigidBodyPriorMean, fit_inverse_dynamics, nominal_predict
from .options import check_out_folder
from .sensing import SensingModel
from .trajectories import SHAPES, JointTrajectory, make_trajectory

PAPER_N = 517_783
#: The learned controllers, keyed by the model they use: the signals it was learned
#: from, with ``_prior`` when the nominal rigid-body model is its prior mean.
GP_CONTROLLERS = {
    "measured": "gp_low",
    "measured_prior": "gp_prior_low",
    "truth": "gp_truth_low",
    "truth_prior": "gp_truth_prior_low",
}
CONTROLLERS = (*GP_CONTROLLERS.values(), "pd_low", "pd_high", "nominal_low")
CONTROLLER_LABELS = {
    "gp_low": "low-gain PD + DTC+ME learned from measurements",
    "gp_prior_low": "low-gain PD + DTC+ME with rigid-body prior mean, from measurements",
    "gp_truth_low": "low-gain PD + DTC+ME learned from simulator truth",
    "gp_truth_prior_low": "low-gain PD + DTC+ME with rigid-body prior mean, from truth",
    "pd_low": "low-gain PD",
    "pd_high": f"high-gain PD ({HIGH_FACTOR:g}x)",
    "nominal_low": "low-gain PD + nominal rigid body",
}
#: Distributions whose versions ``summary.json`` records.
PR2_PACKAGES = ("numpy", "scipy", "scikit-learn", "mujoco", "example-robot-data", "greedygp")


def machine_info() -> dict:
    """This machine and the versions of the example's packages (``summary.json``)."""
    return _machine_info(PR2_PACKAGES)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (defaults: the paper's scale)."""
    p = argparse.ArgumentParser(prog="python -m examples.pr2.run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/pr2"), help="output folder")
    p.add_argument("--tiny", action="store_true", help="smoke run: tiny data, model and motions")
    p.add_argument("--n-train", type=int, default=None,
                   help=f"training samples (default {PAPER_N})")
    p.add_argument("--n-test", type=int, default=None, help="held-out samples (default 30000)")
    p.add_argument("--n-active", type=int, default=None, help="active set size m (default 1000)")
    p.add_argument("--n-em-iter", type=int, default=None, help="generalised EM steps (default 10)")
    p.add_argument("--batch-size", type=int, default=32, help="greedygp insertion block size")
    p.add_argument("--optimize-max-samples", "--m-step-max-samples",
                   dest="m_step_max_samples", type=int, default=None,
                   help="greedygp: rows per M-step (default: all rows, the paper)")
    p.add_argument("--init-lengthscale", type=float, default=None,
                   help="initial SE-ARD length scales as this many input standard deviations "
                        "(default: greedygp's, sqrt(21) = 4.6)")
    p.add_argument("--init-noise-frac", type=float, default=None,
                   help="initial noise variance as a fraction of each joint's torque variance "
                        "(default: greedygp's, 0.5)")
    p.add_argument("--train-on", nargs="+", choices=SIGNALS, default=list(SIGNALS),
                   help="signals to learn from, one model each (default: both; the measured "
                        "one is the default controller gp_low, the truth one gp_truth_low)")
    p.add_argument("--prior-mean", action="store_true",
                   help="also learn, from each --train-on signal, a model with the nominal "
                        "rigid-body model as prior mean (controllers gp_prior_low, "
                        "gp_truth_prior_low)")
    p.add_argument("--blas-threads", type=int, default=None,
                   help="BLAS threads during fitting (default: the BLAS default)")
    p.add_argument("--fit-joints", type=int, nargs="+", default=None, metavar="J",
                   help="only fit these joints (0-6) of every model into OUT/joints*/ and "
                        "stop: processes given disjoint joints share the cores, and the "
                        "run without this option then reads their models back")
    p.add_argument("--reuse-model", action="store_true",
                   help="load OUT/model.ggp (and OUT/model_truth.ggp) instead of fitting, "
                        "if they exist")
    p.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0],
                   help="control rates, Hz")
    p.add_argument("--push-force", type=float, default=15.0,
                   help="push at the tool along -x, N (a positive number)")
    p.add_argument("--seed", type=int, default=0, help="seed of the motions and fits (>= 0)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    tiny = a.tiny
    # "is None", not "or": an explicit 0 is refused below, not replaced by the paper's size
    for name, small, full in (("n_train", 1000, PAPER_N), ("n_test", 300, 30000),
                              ("n_active", 30, 1000), ("n_em_iter", 1, 10)):
        if getattr(a, name) is None:
            setattr(a, name, small if tiny else full)
    # every option is checked here, before minutes of data collection and hours of fitting
    for name in ("n_train", "n_test", "n_active", "batch_size", "m_step_max_samples",
                 "blas_threads"):
        value = getattr(a, name)
        if value is not None and value < 1:
            flag = "optimize-max-samples" if name == "m_step_max_samples" else name
            p.error(f"--{flag.replace('_', '-')} must be positive")
    if a.n_em_iter < 0:
        p.error("--n-em-iter must be non-negative")
    if a.n_active > a.n_train:
        p.error("--n-active must not exceed --n-train")
    if a.init_noise_frac is not None and not 0 < a.init_noise_frac < 1:
        p.error("--init-noise-frac must be in (0, 1)")
    if a.init_lengthscale is not None and not (np.isfinite(a.init_lengthscale)
                                               and a.init_lengthscale > 0):
        p.error("--init-lengthscale must be a positive number")
    if a.fit_joints is not None and any(not 0 <= j < len(ARM_JOINTS) for j in a.fit_joints):
        p.error(f"--fit-joints takes joint indices 0-{len(ARM_JOINTS) - 1} "
                f"({', '.join(ARM_JOINTS)}), got {a.fit_joints}")
    for rate in a.rates:
        try:
            steps_per_cycle(rate)
        except ValueError:
            p.error(f"--rates: {rate:g} Hz does not divide the 1 kHz physics rate")
    if len(set(a.rates)) != len(a.rates):
        # a repeated rate tracked every path twice and merged both runs into one latency row
        p.error(f"--rates: each rate once, got {' '.join(f'{r:g}' for r in a.rates)}")
    # NaN or inf made MuJoCo reset the pushed runs (its "Nan, Inf or huge value in QACC"
    # warning) and compliance.csv then held finite numbers of a simulation that had been
    # restarted; 0 gave a stiffness of 0 N/m
    if not (np.isfinite(a.push_force) and a.push_force > 0):
        p.error(f"--push-force must be a positive number of newtons (the push is along -x), "
                f"got {a.push_force:g}")
    if a.seed < 0:
        # numpy refuses a negative seed, but only once the data collection starts
        p.error(f"--seed must be non-negative, got {a.seed}")
    check_out_folder(p, a.out)
    a.period = 1.5 if tiny else 4.0
    a.laps = 1 if tiny else 2
    a.settle_s = 0.3 if tiny else 1.0
    return a


def _data_files(out: Path, seed: int) -> tuple[Path, Path]:
    """The cached training and test data of ``seed``: ``data_train.npz`` and
    ``data_test.npz`` for seed 0, ``data_train_seed<seed>.npz``, ... for the others (the
    cache does not record the seed, so one file per seed)."""
    tag = "" if seed == 0 else f"_seed{seed}"
    return out / f"data_train{tag}.npz", out / f"data_test{tag}.npz"


def _data(arm: Pr2Arm, path: Path, n: int, seed: int, desc: str, progress: bool,
          sensing: SensingModel) -> Dataset:
    """The ``desc`` data set: collected, or reused from ``path``."""
    ds, seconds = collect_cached(arm, path, n, seed=seed, sensing=sensing, progress=progress,
                                 desc=desc)
    if seconds is None:
        print(f"[data] reusing {path} (using {n} samples)")
    else:
        print(f"[data] {desc}: {n} samples in {seconds:.1f} s -> {path}")
    return ds


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in r])


def _plot_ff_share(out: Path, share_rows: list[list], rates: list[float], timed: str) -> None:
    """Fig. 4b: the timed controller's feed-forward share of torque per joint."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rates), figsize=(6 * len(rates), 3.6), squeeze=False)
    for ax, rate in zip(axes[0], rates, strict=True):
        width = 0.8 / len(SHAPES)
        for i, shape in enumerate(SHAPES):
            for r in share_rows:
                if r[0] == shape and r[1] == rate and r[2] == timed:
                    ax.bar(np.arange(7) + (i - 1) * width, r[3:10], width, label=shape)
        ax.axhline(50, color="k", lw=0.8, ls="--")
        ax.set_xticks(np.arange(7), JOINT_SHORT, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel("feed-forward share of |torque| (%)")
        ax.set_ylim(0, 100)
        ax.set_title(f"{CONTROLLER_LABELS[timed]}, {rate:g} Hz", fontsize=8)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig4b_ff_share.png", dpi=120)
    plt.close(fig)


def _plot_rmse(out: Path, rmse_rows: list[list], rates: list[float],
               controllers: list[str]) -> None:
    """Fig. 4c: task-space RMSE per axis, path, rate and controller."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rates), len(SHAPES), figsize=(4.2 * len(SHAPES), 3.3 * len(rates)),
                             squeeze=False)
    for a, rate in enumerate(rates):
        for b, shape in enumerate(SHAPES):
            ax = axes[a, b]
            width = 0.8 / len(controllers)
            for i, ctrl in enumerate(controllers):
                for r in rmse_rows:
                    if r[0] == shape and r[1] == rate and r[2] == ctrl:
                        shift = (i - (len(controllers) - 1) / 2) * width
                        ax.bar(np.arange(3) + shift, np.array(r[3:6]) * 1e3, width,
                               label=CONTROLLER_LABELS[ctrl])
            ax.set_xticks(np.arange(3), ["x", "y", "z"])
            ax.set_ylabel("RMSE (mm)")
            ax.set_title(f"{shape}, {rate:g} Hz")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig4c_rmse.png", dpi=120)
    plt.close(fig)


def _plot_paths(out: Path, paths: dict[tuple, TrackingResult], rates: list[float]) -> None:
    """Fig. 5: desired vs executed paths (y-z plane) at the paper's 100 Hz."""
    import matplotlib.pyplot as plt

    rate = 100.0 if 100.0 in rates else rates[0]
    fig, axes = plt.subplots(1, len(SHAPES), figsize=(4.2 * len(SHAPES), 4.2), squeeze=False)
    for ax, shape in zip(axes[0], SHAPES, strict=True):
        first = True
        dash_dot_dot = (0, (5, 2, 1, 2, 1, 2))
        for ctrl, style in (("gp_low", "-"), ("gp_prior_low", "--"), ("gp_truth_low", "-."),
                            ("pd_low", ":"), ("pd_high", dash_dot_dot)):
            res = paths.get((shape, rate, ctrl))
            if res is None:
                continue
            if first:
                ax.plot(res.x_des[:, 1], res.x_des[:, 2], "k-", lw=2.5, alpha=0.3, label="desired")
                first = False
            ax.plot(res.x[:, 1], res.x[:, 2], ls=style, lw=1.2, label=CONTROLLER_LABELS[ctrl])
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("y (m)")
        ax.set_ylabel("z (m)")
        ax.set_title(f"{shape}, {rate:g} Hz")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig5_paths.png", dpi=120)
    plt.close(fig)


def _plot_compliance(out: Path, comp_rows: list[list]) -> None:
    """The push: tool deflection and peak joint torque per controller."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ctrls = [c for c in CONTROLLERS if any(r[2] == c for r in comp_rows)]
    width = 0.8 / len(ctrls)
    for i, ctrl in enumerate(ctrls):
        rows = [r for r in comp_rows if r[2] == ctrl]
        shift = (i - (len(ctrls) - 1) / 2) * width
        axes[0].bar(np.arange(len(rows)) + shift, [r[3] * 1e3 for r in rows], width,
                    label=CONTROLLER_LABELS[ctrl])
        axes[1].bar(np.arange(7) + shift,
                    np.max([r[5:12] for r in rows], axis=0), width,
                    label=CONTROLLER_LABELS[ctrl])
    axes[0].set_xticks(np.arange(len(rows)), [f"{r[0]}\n{r[1]:g} Hz" for r in rows],
                       fontsize=7)
    axes[0].set_ylabel("tool deflection by the push (mm)")
    axes[1].set_xticks(np.arange(7), JOINT_SHORT, rotation=35, ha="right", fontsize=8)
    axes[1].set_ylabel("peak |torque| during push (Nm)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig_compliance.png", dpi=120)
    plt.close(fig)


def _plot_latency(out: Path, lat: dict[float, np.ndarray]) -> None:
    """Histogram of the per-cycle feed-forward time of the timed controller."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for rate, v in sorted(lat.items()):
        ax.hist(v * 1e6, bins=100, histtype="step", label=f"{rate:g} Hz loop")
    ax.set_xscale("log")
    ax.set_xlabel("7-joint prediction latency per cycle (us)")
    ax.set_ylabel("cycles")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig_latency.png", dpi=120)
    plt.close(fig)


def _plots(out: Path, rmse_rows: list[list], share_rows: list[list],
           paths: dict[tuple, TrackingResult], comp_rows: list[list],
           lat: dict[float, np.ndarray], controllers: list[str], timed: str) -> None:
    """The figures ``fig4b_ff_share``, ``fig4c_rmse``, ``fig5_paths``, ``fig_compliance`` and
    ``fig_latency`` (PNG) in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    rates = sorted({r[1] for r in rmse_rows})
    _plot_ff_share(out, share_rows, rates, timed)
    _plot_rmse(out, rmse_rows, rates, controllers)
    _plot_paths(out, paths, rates)
    if comp_rows:
        _plot_compliance(out, comp_rows)
    if lat:
        _plot_latency(out, lat)


def _model_files(out: Path, model_key: str) -> tuple[Path, Path, Path]:
    """Model file, output-scale file and checkpoint folder of the model ``model_key``."""
    tag = "" if model_key == "measured" else f"_{model_key}"
    return out / f"model{tag}.ggp", out / f"model{tag}_y_scale.json", out / f"joints{tag}"


def _model_keys(a: argparse.Namespace) -> list[tuple[str, str, bool]]:
    """``(model key, signals, with prior mean)`` of every model to learn, in output order."""
    keys = [(signals, signals, False) for signals in a.train_on]
    if a.prior_mean:
        keys += [(f"{signals}_prior", signals, True) for signals in a.train_on]
    return keys


def _scaled_prior_mean(prior_mean: RigidBodyPriorMean, y_scale: np.ndarray | None):
    """The prior mean in the units a saved model was fitted in (torques / ``y_scale``)."""
    if y_scale is None:
        return prior_mean
    return lambda X: prior_mean(X) / y_scale


def _learn_model(a: argparse.Namespace, train: Dataset, out: Path, model_key: str,
                 signals: str, prior_mean: RigidBodyPriorMean | None,
                 progress: bool) -> tuple[GPFeedforward, np.ndarray]:
    """Fit (or with ``--reuse-model`` load) one 7-joint model; its feed-forward and fit times."""
    import greedygp

    model_path, scale_path, joints_dir = _model_files(out, model_key)
    if a.reuse_model and model_path.exists():
        y_scale = (np.array(json.loads(scale_path.read_text())) if scale_path.exists()
                   else None)
        model = greedygp.load(model_path, prior_mean=(
            None if prior_mean is None else _scaled_prior_mean(prior_mean, y_scale)))
        n_outputs = np.atleast_1d(getattr(model, "n_active_", [])).size
        if getattr(model, "n_features_in_", None) != 21 or n_outputs != 7:
            raise ValueError(
                f"--reuse-model: {model_path} is not a PR2 arm model (it has "
                f"{getattr(model, 'n_features_in_', '?')} inputs and {n_outputs} outputs, "
                "not [q, qd, qdd] = 21 and 7 torques); run without --reuse-model to fit one")
        times = np.asarray(getattr(model, "fit_time_", [np.nan] * 7), dtype=float)
        print(f"[learn] reusing {model_path} (fitted on {model.n_samples_} samples, "
              f"m={max(np.atleast_1d(model.n_active_))}, "
              f"{model.get_params()['n_em_iter']} EM steps)")
    else:
        X_train = train.inputs(signals)
        t0 = time.perf_counter()
        rep = fit_inverse_dynamics(
            X_train, train.targets(signals), progress=progress, checkpoint_dir=joints_dir,
            prior_mean=prior_mean, **_fit_options(a, X_train))
        model, times, y_scale = rep.model, rep.fit_time_s, rep.y_scale
        # the output scale first, after the old model is gone: a kill between the two
        # leaves no model (the next run fits again), never a model that --reuse-model
        # would read with another run's scale or without one
        model_path.unlink(missing_ok=True)
        if y_scale is not None:
            scale_path.write_text(json.dumps(y_scale.tolist()))
        elif scale_path.exists():
            scale_path.unlink()
        model.save(model_path)
        print(f"[learn] {model_key}: {a.n_train} samples, m={a.n_active}, "
              f"{a.n_em_iter} EM steps: {time.perf_counter() - t0:.1f} s")
    return GPFeedforward(model, model_path, y_scale=y_scale, prior_mean=prior_mean), times


def _fit_options(a: argparse.Namespace, X_train: np.ndarray) -> dict:
    """The options of :func:`fit_inverse_dynamics` that the command line sets."""
    return dict(n_active=a.n_active, n_em_iter=a.n_em_iter, batch_size=a.batch_size,
                optimize_max_samples=a.m_step_max_samples, random_state=a.seed,
                lengthscale=(None if a.init_lengthscale is None
                             else a.init_lengthscale * X_train.std(axis=0)),
                noise_frac=a.init_noise_frac, blas_threads=a.blas_threads)


def _fit_joints_only(a: argparse.Namespace, train: Dataset, out: Path, model_key: str,
                     signals: str, prior_mean: RigidBodyPriorMean | None,
                     progress: bool) -> None:
    """``--fit-joints``: fit those joints of one model into its checkpoint folder."""
    joints_dir = _model_files(out, model_key)[2]
    X_train = train.inputs(signals)
    fit_inverse_dynamics(X_train, train.targets(signals), progress=progress,
                         checkpoint_dir=joints_dir, prior_mean=prior_mean,
                         joints=a.fit_joints, **_fit_options(a, X_train))


def _learning_table(a: argparse.Namespace, test: Dataset, learned: dict[str, GPFeedforward],
                    fit_times: dict[str, np.ndarray], nominal: Pr2Arm,
                    summary: dict) -> list[list]:
    """Held-out NMSE per model and joint (``learning.csv`` rows; also into ``summary``).

    On the measured test signals against the logged torques (what a real robot can
    check), and on the true test states against the true torques.
    """
    X_meas, X_true = test.inputs("measured"), test.inputs("truth")
    predictors = {key: ff.predict_batch for key, ff in learned.items()}
    predictors["nominal"] = lambda X: nominal_predict(nominal, X)
    rows = []
    summary["learning"] = {}
    for name, predict in predictors.items():
        vs_meas = nmse(test.targets("measured"), predict(X_meas))
        vs_true = nmse(test.targets("truth"), predict(X_true))
        times = fit_times.get(name, np.full(7, np.nan))
        summary["learning"][name] = {"fit_time_s": times.tolist(),
                                     "nmse_vs_measured": vs_meas.tolist(),
                                     "nmse_vs_truth": vs_true.tolist()}
        # a model's own sizes: with --reuse-model they can differ from this run's options
        model = learned[name].model if name in learned else None
        n_train = a.n_train if model is None else int(model.n_samples_)
        n_active = (np.full(7, a.n_active) if model is None
                    else np.broadcast_to(np.atleast_1d(model.n_active_), (7,)))
        n_em_iter = a.n_em_iter if model is None else int(model.get_params()["n_em_iter"])
        for j in range(7):
            rows.append([name, ARM_JOINTS[j], n_train, int(n_active[j]), n_em_iter,
                         float(times[j]), float(vs_meas[j]), float(vs_true[j])])
            print(f"  {name:14s} {ARM_JOINTS[j]:24s} fit {times[j]:8.1f} s  NMSE vs measured "
                  f"{vs_meas[j]:.4f}  vs truth {vs_true[j]:.4f}")
    return rows


Gains = tuple[np.ndarray, np.ndarray, Feedforward | None]


def _controller_gains(learned: dict[str, GPFeedforward], nominal: Pr2Arm) -> dict[str, Gains]:
    """``controller -> (Kp, Kd, feed-forward)``, in the order of ``CONTROLLERS``."""
    ffs: dict[str, Gains] = {GP_CONTROLLERS[key]: (LOW_KP, LOW_KD, ff)
                             for key, ff in learned.items()}
    ffs.update({
        "pd_low": (LOW_KP, LOW_KD, None),
        "pd_high": (HIGH_FACTOR * LOW_KP, HIGH_FACTOR * LOW_KD, None),
        "nominal_low": (LOW_KP, LOW_KD, InverseDynamicsFeedforward(nominal)),
    })
    return {c: ffs[c] for c in CONTROLLERS if c in ffs}


@dataclass
class TrackingTables:
    """Rows of the tracking outputs and the runs behind them.

    Attributes
    ----------
    rmse, share, compliance : list of list
        Rows of ``rmse.csv``, ``ff_share.csv`` and ``compliance.csv``.
    paths : dict
        ``(shape, rate, controller) -> TrackingResult`` of the runs without push.
    latency : dict
        ``rate -> per-cycle feed-forward times (s)`` of the timed controller.
    """

    rmse: list[list] = field(default_factory=list)
    share: list[list] = field(default_factory=list)
    compliance: list[list] = field(default_factory=list)
    paths: dict[tuple, TrackingResult] = field(default_factory=dict)
    latency: dict[float, np.ndarray] = field(default_factory=dict)


def _track(arm: Pr2Arm, traj: JointTrajectory, shape: str, rate: float, ctrl: str,
           gains: Gains, settle_s: float, tables: TrackingTables) -> TrackingResult:
    """One tracking run without push; its RMSE and feed-forward share rows."""
    kp, kd, ff = gains
    res = run_tracking(arm, traj, kp, kd, ff, rate_hz=rate, settle_s=settle_s)
    tables.paths[(shape, rate, ctrl)] = res
    e = res.rmse_xyz()
    tables.rmse.append([shape, rate, ctrl, *map(float, e),
                        float(np.sqrt(np.mean(np.sum((res.x - res.x_des) ** 2, 1)))),
                        float(np.abs(res.tau).max())])
    tables.share.append([shape, rate, ctrl, *map(float, res.ff_share())])
    print(f"[track] {shape:6s} {rate:6g} Hz {ctrl:18s} RMSE xyz (mm) "
          f"{np.array2string(e * 1e3, precision=2)}  ff share "
          f"{np.array2string(res.ff_share(), precision=0)}")
    return res


def _push(arm: Pr2Arm, traj: JointTrajectory, shape: str, rate: float, ctrl: str,
          gains: Gains, push: Push, settle_s: float, tables: TrackingTables) -> None:
    """The same run with a push: tool deflection and peak torques (``compliance.csv`` row)."""
    kp, kd, ff = gains
    base = tables.paths[(shape, rate, ctrl)]
    res = run_tracking(arm, traj, kp, kd, ff, rate_hz=rate, push=push, settle_s=settle_s)
    w = res.push > 0
    defl = np.linalg.norm(res.x - base.x, axis=1)
    peak = np.abs(res.tau[w]).max(axis=0)
    extra = np.abs(res.tau[w] - base.tau[w]).max(axis=0)  # the push response alone
    force = float(np.linalg.norm(push.force))
    tables.compliance.append([shape, rate, ctrl, float(defl.max()),
                              float(force / max(defl.max(), 1e-12)), *map(float, peak),
                              float(np.abs(base.tau[w]).max()), *map(float, extra)])
    print(f"[push]  {shape:6s} {rate:6g} Hz {ctrl:18s} deflection "
          f"{defl.max() * 1e3:6.1f} mm, peak |tau| {np.array2string(peak, precision=1)}")


def _tracking(a: argparse.Namespace, arm: Pr2Arm, ffs: dict[str, Gains],
              timed: str) -> TrackingTables:
    """Every shape at every rate with every controller, then the pushes."""
    trajs = {s: make_trajectory(arm, s, period=a.period * (1.5 if s == "star" else 1.0),
                                laps=a.laps) for s in SHAPES}
    pushed = [c for c in ffs if c in (*GP_CONTROLLERS.values(), "pd_high")]
    tables = TrackingTables()
    latency: dict[float, list[np.ndarray]] = {}
    for rate in a.rates:
        for shape, traj in trajs.items():
            for ctrl, gains in ffs.items():
                res = _track(arm, traj, shape, rate, ctrl, gains, a.settle_s, tables)
                if ctrl == timed:
                    latency.setdefault(rate, []).append(res.ff_latency_s)
            # compliance: the same run with a push, compliant vs. stiff
            T = traj.duration
            push = Push(force=np.array([-a.push_force, 0.0, 0.0]), t_start=0.4 * T,
                        duration=min(1.0, 0.25 * T))
            for ctrl in pushed:
                _push(arm, traj, shape, rate, ctrl, ffs[ctrl], push, a.settle_s, tables)
    tables.latency = {rate: np.concatenate(v) for rate, v in latency.items()}
    return tables


def _latency_rows(latency: dict[float, np.ndarray], backend: str) -> list[list]:
    """``latency.csv`` rows: per-cycle feed-forward time statistics per control rate, ms."""
    rows = []
    for rate, v in latency.items():
        rows.append([rate, backend, len(v), float(np.mean(v) * 1e3),
                     float(np.median(v) * 1e3), float(np.percentile(v, 99) * 1e3),
                     float(v.max() * 1e3)])
        print(f"[latency] {rate:g} Hz, {backend}: mean {np.mean(v) * 1e3:.3f} ms, "
              f"median {np.median(v) * 1e3:.3f} ms, p99 {np.percentile(v, 99) * 1e3:.3f} ms, "
              f"max {v.max() * 1e3:.3f} ms (paper: < 3 ms for all seven)")
    return rows


def _write_tracking(out: Path, tables: TrackingTables, lat_rows: list[list]) -> None:
    """``rmse.csv``, ``ff_share.csv``, ``latency.csv`` and ``compliance.csv``."""
    _write_csv(out / "rmse.csv",
               ["trajectory", "rate_hz", "controller", "rmse_x_m", "rmse_y_m", "rmse_z_m",
                "rmse_norm_m", "max_abs_torque_nm"], tables.rmse)
    _write_csv(out / "ff_share.csv", ["trajectory", "rate_hz", "controller", *JOINT_SHORT],
               tables.share)
    _write_csv(out / "latency.csv",
               ["rate_hz", "backend", "cycles", "mean_ms", "median_ms", "p99_ms", "max_ms"],
               lat_rows)
    _write_csv(out / "compliance.csv",
               ["trajectory", "rate_hz", "controller", "max_deflection_m", "stiffness_n_per_m",
                *[f"peak_tau_{j}" for j in JOINT_SHORT], "peak_tau_no_push",
                *[f"extra_tau_{j}" for j in JOINT_SHORT]], tables.compliance)


def main(argv: list[str] | None = None) -> dict:
    """Run the experiment; returns the summary written to ``OUT/summary.json``."""
    a = parse_args(argv)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    progress = not a.no_progress
    t_start = time.perf_counter()
    arm = build_arm()
    nominal = nominal_arm(arm)
    summary: dict = {"args": {k: (str(v) if isinstance(v, Path) else v)
                              for k, v in vars(a).items()},
                     "machine": machine_info()}

    sensing = SensingModel()
    summary["sensing"] = json.loads(sensing.to_json())
    train_path, test_path = _data_files(out, a.seed)
    train = _data(arm, train_path, a.n_train, a.seed, "train", progress, sensing)
    test = _data(arm, test_path, a.n_test, a.seed + 1, "test", progress, sensing)

    if a.fit_joints is not None:
        for key, signals, with_prior in _model_keys(a):
            prior_mean = RigidBodyPriorMean(nominal) if with_prior else None
            _fit_joints_only(a, train, out, key, signals, prior_mean, progress)
        print(f"[done] joints {a.fit_joints} fitted into {out}/joints*/ "
              f"({time.perf_counter() - t_start:.0f} s)")
        return summary

    learned: dict[str, GPFeedforward] = {}
    fit_times: dict[str, np.ndarray] = {}
    for key, signals, with_prior in _model_keys(a):
        prior_mean = RigidBodyPriorMean(nominal) if with_prior else None
        learned[key], fit_times[key] = _learn_model(a, train, out, key, signals, prior_mean,
                                                    progress)
    _write_csv(out / "learning.csv",
               ["model", "joint", "n_train", "n_active", "n_em_iter", "fit_time_s",
                "nmse_vs_measured", "nmse_vs_truth"],
               _learning_table(a, test, learned, fit_times, nominal, summary))

    ffs = _controller_gains(learned, nominal)
    timed = next(c for c in ffs if c in GP_CONTROLLERS.values())
    tables = _tracking(a, arm, ffs, timed)
    backend = ffs[timed][2].backend  # type: ignore[union-attr]
    lat_rows = _latency_rows(tables.latency, backend)
    _write_tracking(out, tables, lat_rows)
    _plots(out, tables.rmse, tables.share, tables.paths, tables.compliance, tables.latency,
           list(ffs), timed)
    summary["latency"] = {str(r[0]): dict(zip(["backend", "cycles", "mean_ms", "median_ms",
                                               "p99_ms", "max_ms"], r[1:], strict=True))
                          for r in lat_rows}
    summary["wall_time_s"] = time.perf_counter() - t_start
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=2)
    print(f"[done] {summary['wall_time_s']:.0f} s, outputs in {out}")
    return summary


if __name__ == "__main__":
    main()
