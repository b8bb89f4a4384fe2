"""The PR2 payload experiment: online learning while the arm tracks (issue 13, item 6).

A payload (default 1.5 kg) is attached at the gripper of the simulated arm. The
arm then tracks the circle, figure-eight and star paths with the low PD gains and
the learned feed-forward, under:

* ``no_adaptation``: the fitted model as it is;
* ``online``: ``partial_fit`` with one row per control cycle (100 Hz, and the other
  ``--rates``), forgetting ``--forgetting``, active set fixed;
* ``online_growth``: the same with growth (``max_active = m + --extra-active``);
* ``refit``: the reference, a model fitted offline on rows logged with the payload
  (one pass of every path under ``no_adaptation``);
* ``issgpr``: the peer, incremental sparse-spectrum GP regression
  (``benchmarks/ssgpr.py``) started from the same training rows and updated on the
  same stream.

Each row of the stream is formed one control period late, from what the
controller can measure: the encoder-quantised position (sensing model), the
velocity at the cycle, the acceleration as the velocity difference over the
period, and the logged effort (the applied torque plus the sensing model's bias
and noise). Every controller starts each path from the fitted model (the online
state does not carry over between paths).

Outputs in ``--out``: ``payload_rmse.csv`` (per path, rate, controller: RMSE of the
first and the last lap, recovery time), ``payload_rmse_over_time.csv`` (sliding
window), ``payload_latency.csv`` (update + predict per control cycle),
``payload_rmse.png``, ``summary.json``.

Tiny run (CI, fits its own tiny model)::

    python -m examples.pr2.payload --tiny --out /tmp/pr2-payload-tiny

From a fitted model (e.g. the reduced run of docs/robot.md)::

    python -m examples.pr2.payload --model results/pr2-measured-100k/model.ggp \\
        --train-data results/pr2-measured-100k/data_train.npz --out results/pr2-payload
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from .arm import SIM_DT, Pr2Arm, build_arm
from .control import LOW_KD, LOW_KP
from .sensing import SensingModel
from .trajectories import SHAPES, JointTrajectory, make_trajectory

CONDITIONS = ("no_adaptation", "online", "online_growth", "refit", "issgpr")
RECOVERY_FACTOR = 1.2
"""Recovered once the sliding RMSE stays within this factor of the no-payload RMSE."""


# ------------------------------------------------------------------ the payload
def with_payload(arm: Pr2Arm, mass_kg: float) -> Pr2Arm:
    """A copy of ``arm`` with a point mass ``mass_kg`` at the tool site.

    The mass is merged into the tool's body: new mass, centre of mass and inertia
    (parallel-axis theorem, re-diagonalised into MuJoCo's principal frame).

    Parameters
    ----------
    arm : Pr2Arm
    mass_kg : float
        Payload mass, kg (>= 0).

    Returns
    -------
    Pr2Arm
    """
    if not (math.isfinite(mass_kg) and mass_kg >= 0):
        raise ValueError(f"payload mass must be a finite number >= 0 kg, got {mass_kg!r}")
    model = copy.deepcopy(arm.model)
    body = arm.tool_body
    if int(model.site_bodyid[arm.tool_site]) != body:
        raise ValueError("the tool site is not on the tool body")
    m0 = float(model.body_mass[body])
    c0 = np.array(model.body_ipos[body])
    p = np.array(model.site_pos[arm.tool_site])
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.body_iquat[body])
    rot = rot.reshape(3, 3)
    inertia = rot @ np.diag(model.body_inertia[body]) @ rot.T
    m1 = m0 + mass_kg
    c1 = (m0 * c0 + mass_kg * p) / m1

    def shift(mass: float, r: np.ndarray) -> np.ndarray:
        return mass * (float(r @ r) * np.eye(3) - np.outer(r, r))

    inertia = inertia + shift(m0, c0 - c1) + shift(mass_kg, p - c1)
    principal, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, axes.flatten())
    model.body_mass[body] = m1
    model.body_ipos[body] = c1
    model.body_inertia[body] = np.maximum(principal, 1e-9)
    model.body_iquat[body] = quat
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return replace(arm, model=model)


# ------------------------------------------------------------------ controllers
class Adaptive:
    """Feed-forward from a fitted greedygp model, optionally updated online.

    Parameters
    ----------
    model : greedygp.SparseGPRegressor
        Fitted on ``[q, qd, qdd]`` (21) -> 7 torques; copied, never modified.
    update : bool
        Call ``partial_fit`` with each observed row.
    y_scale : ndarray of shape (7,) or None
        Output scale of the fit (:class:`examples.pr2.learn.FitReport`).
    **online_params
        ``forgetting``, ``max_active``, ... (``set_params`` of the copy).
    """

    def __init__(self, model, update: bool, y_scale: np.ndarray | None = None,
                 **online_params) -> None:
        self.model = copy.deepcopy(model)
        self.model.set_params(**online_params)
        self.update = update
        self.y_scale = np.ones(7) if y_scale is None else np.asarray(y_scale, float)
        self._x = np.empty((1, 21))

    def feedforward(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torques (7,) for one desired state."""
        x = self._x
        x[0, :7], x[0, 7:14], x[0, 14:] = q, qd, qdd
        return self.model.predict(x)[0] * self.y_scale

    def observe(self, x: np.ndarray, tau: np.ndarray) -> None:
        """One measured row: ``x`` (21,), logged torques ``tau`` (7,)."""
        if self.update:
            self.model.partial_fit(x[None, :], (tau / self.y_scale)[None, :])


class IssgprPeer:
    """I-SSGPR (Gijsberts and Metta 2013) per joint, on greedygp's standardisation.

    Parameters
    ----------
    model : greedygp.SparseGPRegressor
        Gives the input/target standardisation and each joint's hyperparameters.
    X_train : ndarray of shape (n, 21)
    Y_train : ndarray of shape (n, 7)
        The rows the model was fitted on (the peer is fitted on them in batch).
    n_frequencies : int
    y_scale : ndarray of shape (7,) or None
    """

    def __init__(self, model, X_train: np.ndarray, Y_train: np.ndarray, n_frequencies: int,
                 y_scale: np.ndarray | None = None, chunk: int = 5000) -> None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
        from ssgpr import IncrementalSSGPR

        self.y_scale = np.ones(7) if y_scale is None else np.asarray(y_scale, float)
        self.x_mean, self.x_scale = model.x_mean_, model.x_scale_
        self.outs = model.predictors_
        Z = (X_train - self.x_mean) / self.x_scale
        self.peers = []
        for j, out in enumerate(self.outs):
            hyp = out.hyperparameters
            peer = IncrementalSSGPR(np.asarray(hyp.lengthscale, float), hyp.signal_var,
                                    hyp.noise_var, n_frequencies, seed=j)
            y = (Y_train[:, j] / self.y_scale[j] - out.y_mean) / out.y_scale
            for s in range(0, len(Z), chunk):
                peer.fit_batch(Z[s:s + chunk], y[s:s + chunk])
            self.peers.append(peer)

    def snapshot(self) -> IssgprPeer:
        """An independent copy (each path starts from the fitted peer)."""
        return copy.deepcopy(self)

    def feedforward(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        z = (np.concatenate([q, qd, qdd]) - self.x_mean) / self.x_scale
        return np.array([
            (out.y_mean + out.y_scale * peer.predict(z[None, :])[0]) * self.y_scale[j]
            for j, (out, peer) in enumerate(zip(self.outs, self.peers, strict=True))
        ])

    def observe(self, x: np.ndarray, tau: np.ndarray) -> None:
        z = (x - self.x_mean) / self.x_scale
        for j, (out, peer) in enumerate(zip(self.outs, self.peers, strict=True)):
            peer.update(z, (tau[j] / self.y_scale[j] - out.y_mean) / out.y_scale)


# ------------------------------------------------------------------ the loop
@dataclass
class AdaptiveRun:
    """Logs of one closed-loop run with online updates.

    Attributes
    ----------
    t : ndarray of shape (n,)
        Physics-step times, s.
    error : ndarray of shape (n,)
        Task-space tracking error norm, m.
    rows_X : ndarray of shape (c, 21)
    rows_tau : ndarray of shape (c, 7)
        The measured stream (inputs, logged torques), one row per control cycle.
    predict_s, update_s : ndarray of shape (c,)
        Wall-clock time of the feed-forward and of the update per cycle, s.
    max_abs_torque : float
    """

    t: np.ndarray
    error: np.ndarray
    rows_X: np.ndarray
    rows_tau: np.ndarray
    predict_s: np.ndarray
    update_s: np.ndarray
    max_abs_torque: float


def run_adaptive(
    arm: Pr2Arm,
    traj: JointTrajectory,
    feedforward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
    observe: Callable[[np.ndarray, np.ndarray], None] | None,
    *,
    rate_hz: float = 100.0,
    settle_s: float = 0.3,
    sensing: SensingModel | None = None,
    seed: int = 0,
) -> AdaptiveRun:
    """Track ``traj`` with ``feedforward + low-gain PD``, feeding ``observe`` each cycle.

    Same control law, counterbalance, clamping and zero-order hold as
    :func:`examples.pr2.control.run_tracking`; ``observe(x, tau_logged)`` gets the
    row of the previous control cycle (module doc) before the next feed-forward.
    """
    sensing = sensing or SensingModel()
    rng = np.random.default_rng(seed)
    n_hold = int(round(1.0 / (rate_hz * SIM_DT)))
    if n_hold < 1 or abs(1.0 / (rate_hz * SIM_DT) - n_hold) > 1e-9:
        raise ValueError(f"rate_hz={rate_hz} must divide the 1 kHz physics rate")
    period = n_hold * SIM_DT
    m, d = arm.model, mujoco.MjData(arm.model)
    lim, cb, site = arm.effort_limit, arm.cb_coef, arm.tool_site
    n_settle = int(round(settle_s / SIM_DT / n_hold)) * n_hold
    n_run = int(round(traj.duration / SIM_DT)) + 1
    t_all = (np.arange(n_settle + n_run) - n_settle) * SIM_DT
    q_ref, v_ref, a_ref = traj(t_all)
    mujoco.mj_resetData(m, d)
    d.qpos[:] = q_ref[0]
    mujoco.mj_forward(m, d)
    x_des = np.empty((n_run, 3))
    dx = mujoco.MjData(m)
    for i in range(n_run):  # desired tool path
        dx.qpos[:] = q_ref[n_settle + i]
        mujoco.mj_kinematics(m, dx)
        x_des[i] = dx.site_xpos[site]
    error = np.empty(n_run)
    rows_X, rows_tau, predict_s, update_s = [], [], [], []
    tau = np.zeros(7)
    pending = None  # (q_measured, qd, tau_logged) of the previous cycle
    max_tau = 0.0
    for s in range(n_settle + n_run):
        if s % n_hold == 0:
            qd_now = d.qvel.copy()
            if pending is not None:
                q_meas, qd_prev, tau_logged = pending
                x_row = np.concatenate([q_meas, qd_prev, (qd_now - qd_prev) / period])
                t0 = time.perf_counter()
                if observe is not None and s > n_settle:
                    observe(x_row, tau_logged)
                dt_update = time.perf_counter() - t0
                if s > n_settle:
                    rows_X.append(x_row)
                    rows_tau.append(tau_logged)
            else:
                dt_update = 0.0
            t0 = time.perf_counter()
            ff = (np.zeros(7) if feedforward is None
                  else np.asarray(feedforward(q_ref[s], v_ref[s], a_ref[s]), float))
            dt_predict = time.perf_counter() - t0
            if s >= n_settle:
                predict_s.append(dt_predict)
                update_s.append(dt_update)
            fb = LOW_KP * (q_ref[s] - d.qpos) + LOW_KD * (v_ref[s] - d.qvel)
            tau = np.clip(ff + fb, -lim, lim)
            tau_logged = sensing.measure_torque(tau[None, :], rng)[0]
            pending = (sensing.quantize(d.qpos.copy()[None, :])[0], qd_now, tau_logged)
        lift, roll = d.qpos[1], d.qpos[2]
        cl, sl, cr, sr = math.cos(lift), math.sin(lift), math.cos(roll), math.sin(roll)
        feats = np.array([1.0, cl, sl, cr, sr, cl * cr, cl * sr, sl * cr, sl * sr])
        d.qfrc_applied[1:3] = cb @ feats
        d.ctrl[:] = tau
        mujoco.mj_step(m, d)
        if s >= n_settle:
            i = s - n_settle
            error[i] = np.linalg.norm(d.site_xpos[site] - x_des[i])
            max_tau = max(max_tau, float(np.abs(tau).max()))
    return AdaptiveRun(
        t=t_all[n_settle:], error=error,
        rows_X=np.array(rows_X).reshape(-1, 21), rows_tau=np.array(rows_tau).reshape(-1, 7),
        predict_s=np.array(predict_s), update_s=np.array(update_s), max_abs_torque=max_tau,
    )


def sliding_rmse(t: np.ndarray, error: np.ndarray, window_s: float) -> np.ndarray:
    """RMSE of ``error`` (n,) over the trailing ``window_s`` at each time ``t`` (n,)."""
    csum = np.concatenate([[0.0], np.cumsum(error**2)])
    start = np.searchsorted(t, t - window_s, side="left")
    count = np.arange(1, len(t) + 1) - start
    return np.sqrt((csum[1:] - csum[start]) / count)


def recovery_time(t: np.ndarray, rmse: np.ndarray, target: float, window_s: float) -> float:
    """First time from which ``rmse`` (n,) stays <= ``target``; NaN if never.

    Times before one full window are not counted (the window is not yet full).
    """
    ok = (rmse <= target) | (t < t[0] + window_s)
    bad = np.flatnonzero(~ok)
    if bad.size == 0:
        return float(t[0] + window_s)
    if bad[-1] == len(t) - 1:
        return math.nan
    return float(t[bad[-1] + 1])


# ------------------------------------------------------------------ the experiment
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m examples.pr2.payload", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/pr2-payload"))
    p.add_argument("--tiny", action="store_true", help="fit a tiny model; short paths (CI)")
    p.add_argument("--model", type=Path, default=None, help="fitted model file (.ggp)")
    p.add_argument("--train-data", type=Path, default=None,
                   help="the model's training data (.npz of examples.pr2.collect), for I-SSGPR")
    p.add_argument("--signals", default="measured", choices=("measured", "truth"))
    p.add_argument("--payload-kg", type=float, default=1.5)
    p.add_argument("--rates", type=float, nargs="+", default=[100.0])
    p.add_argument("--forgetting", type=float, default=0.998)
    p.add_argument("--extra-active", type=int, default=50, help="growth budget above m")
    p.add_argument("--issgpr-frequencies", type=int, default=200)
    p.add_argument("--issgpr-rows", type=int, default=20000,
                   help="training rows the peer is fitted on (the first ones)")
    p.add_argument("--laps", type=int, default=3)
    p.add_argument("--period", type=float, default=4.0)
    p.add_argument("--window", type=float, default=1.0, help="sliding RMSE window, s")
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.tiny:
        a.laps, a.period = min(a.laps, 2), 1.5
        a.issgpr_frequencies = min(a.issgpr_frequencies, 40)
    if a.model is None and not a.tiny:
        p.error("--model is required unless --tiny")
    return a


def _tiny_model(arm: Pr2Arm, seed: int):
    import greedygp

    from .collect import collect

    data = collect(arm, 600, seed=seed, sensing=SensingModel(), progress=False, desc="tiny")
    model = greedygp.SparseGPRegressor(n_active=30, n_em_iter=1, m_step_iter=3, batch_size=8,
                                       random_state=seed)
    return model.fit(data.inputs("measured"), data.targets("measured")), data


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def main(argv: list[str] | None = None) -> dict:
    """Run the experiment; returns the summary written to ``OUT/summary.json``."""
    import greedygp

    a = parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    arm = build_arm()
    loaded = with_payload(arm, a.payload_kg)
    t_start = time.perf_counter()
    y_scale = None
    if a.tiny:
        model, data = _tiny_model(arm, a.seed)
    else:
        model = greedygp.load(a.model)
        scale = a.model.with_name(a.model.stem + "_y_scale.json")  # as examples.pr2.run
        if scale.exists():
            y_scale = np.array(json.loads(scale.read_text()))
        data = None
        if a.train_data is not None and "issgpr" in a.conditions:
            from .collect import Dataset

            data = Dataset.load(a.train_data).head(a.issgpr_rows)
    m = int(max(model.n_active_))
    peer = None
    if "issgpr" in a.conditions and data is not None:
        X_tr, Y_tr = data.inputs(a.signals), data.targets(a.signals)
        peer = IssgprPeer(model, X_tr, Y_tr, a.issgpr_frequencies, y_scale)
    trajs = {s: make_trajectory(arm, s, period=a.period * (1.5 if s == "star" else 1.0),
                                laps=a.laps) for s in a.shapes}
    summary_rows, time_rows, lat_rows, curves = [], [], [], {}
    for rate in a.rates:
        for shape, traj in trajs.items():
            base = Adaptive(model, update=False, y_scale=y_scale)
            ref_run = run_adaptive(arm, traj, base.feedforward, None, rate_hz=rate,
                                   seed=a.seed)
            reference_rmse = float(np.sqrt(np.mean(ref_run.error**2)))
            runs: dict[str, AdaptiveRun] = {}
            for cond in a.conditions:
                if cond == "no_adaptation":
                    ctrl = Adaptive(model, update=False, y_scale=y_scale)
                elif cond == "online":
                    ctrl = Adaptive(model, update=True, y_scale=y_scale,
                                    forgetting=a.forgetting)
                elif cond == "online_growth":
                    ctrl = Adaptive(model, update=True, y_scale=y_scale,
                                    forgetting=a.forgetting, max_active=m + a.extra_active)
                elif cond == "refit":
                    stream = runs.get("no_adaptation") or run_adaptive(
                        loaded, traj, base.feedforward, None, rate_hz=rate, seed=a.seed)
                    refit = greedygp.SparseGPRegressor(
                        n_active=min(m, len(stream.rows_X)), n_em_iter=3, m_step_iter=5,
                        batch_size=8, random_state=a.seed)
                    refit.fit(stream.rows_X, stream.rows_tau / (1.0 if y_scale is None
                                                                 else y_scale))
                    ctrl = Adaptive(refit, update=False, y_scale=y_scale)
                else:
                    if peer is None:
                        continue
                    ctrl = peer.snapshot()
                run = run_adaptive(loaded, traj, ctrl.feedforward,
                                   getattr(ctrl, "observe", None), rate_hz=rate, seed=a.seed)
                runs[cond] = run
                rmse_t = sliding_rmse(run.t, run.error, a.window)
                curves[(shape, rate, cond)] = (run.t, rmse_t)
                lap = traj.duration / a.laps
                first = run.error[run.t < lap]
                last = run.error[run.t >= traj.duration - lap]
                rec = recovery_time(run.t, rmse_t, RECOVERY_FACTOR * reference_rmse, a.window)
                total = run.predict_s + run.update_s
                summary_rows.append([
                    shape, rate, cond, a.payload_kg, reference_rmse,
                    float(np.sqrt(np.mean(run.error**2))), float(np.sqrt(np.mean(first**2))),
                    float(np.sqrt(np.mean(last**2))), rec, run.max_abs_torque])
                lat_rows.append([
                    shape, rate, cond, len(total), float(np.median(run.predict_s) * 1e3),
                    float(np.median(run.update_s) * 1e3), float(np.median(total) * 1e3),
                    float(np.percentile(total, 99) * 1e3), float(total.max() * 1e3)])
                step = max(1, int(round(0.05 / SIM_DT)))
                for ti, ri in zip(run.t[::step], rmse_t[::step], strict=True):
                    time_rows.append([shape, rate, cond, float(ti), float(ri)])
                print(f"[payload] {shape:6s} {rate:6g} Hz {cond:14s} RMSE "
                      f"{summary_rows[-1][5] * 1e3:7.2f} mm (no payload "
                      f"{reference_rmse * 1e3:.2f}), last lap {summary_rows[-1][7] * 1e3:7.2f} "
                      f"mm, recovered at {rec:.2f} s, update+predict p99 "
                      f"{lat_rows[-1][7]:.2f} ms", flush=True)
    _write_csv(a.out / "payload_rmse.csv",
               ["trajectory", "rate_hz", "controller", "payload_kg", "no_payload_rmse_m",
                "rmse_m", "rmse_first_lap_m", "rmse_last_lap_m", "recovery_time_s",
                "max_abs_torque_nm"], summary_rows)
    _write_csv(a.out / "payload_rmse_over_time.csv",
               ["trajectory", "rate_hz", "controller", "t_s", "sliding_rmse_m"], time_rows)
    _write_csv(a.out / "payload_latency.csv",
               ["trajectory", "rate_hz", "controller", "cycles", "predict_median_ms",
                "update_median_ms", "total_median_ms", "total_p99_ms", "total_max_ms"],
               lat_rows)
    _plot(a.out / "payload_rmse.png", curves, summary_rows, a)
    from .run import machine_info

    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "machine": machine_info(), "m": m,
               "wall_time_s": time.perf_counter() - t_start}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(path: Path, curves: dict, summary_rows: list, a: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(s, r) for s, r, _ in curves})
    fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.6 * len(keys)), squeeze=False)
    for ax, (shape, rate) in zip(axes[:, 0], keys, strict=True):
        for cond in CONDITIONS:
            if (shape, rate, cond) in curves:
                t, r = curves[(shape, rate, cond)]
                ax.plot(t, r * 1e3, label=cond)
        ref = next(row[4] for row in summary_rows if row[0] == shape and row[1] == rate)
        ax.axhline(RECOVERY_FACTOR * ref * 1e3, color="k", ls="--", lw=0.8,
                   label=f"{RECOVERY_FACTOR}x no-payload RMSE")
        ax.set_title(f"{shape}, {rate:g} Hz, {a.payload_kg} kg payload", fontsize=9)
        ax.set_ylabel(f"RMSE ({a.window:g} s window), mm")
        ax.set_yscale("log")
    axes[-1, 0].set_xlabel("t, s")
    axes[0, 0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
