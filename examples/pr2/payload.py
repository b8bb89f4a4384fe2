"""The PR2 payload experiment: online learning while the arm tracks (issue 13, item 6).

A payload (default 1.5 kg) is attached at the gripper of the simulated arm. The
arm then tracks the circle, figure-eight and star paths with the low PD gains and
the learned feed-forward, under:

* ``no_adaptation``: the fitted model as it is (predicted by the C predictor,
  :class:`greedygp.realtime.RealtimePredictor`, when it is built);
* ``online``: the C online update (:class:`greedygp.realtime_online.RealtimeOnlineModel`,
  exclusive mode) with one row per control cycle at each of ``--rates``, fused with
  the next feed-forward (``ggrt_online_step``), active set fixed, one controller per
  ``--forgetting`` value (named ``online_f<value>``; the value is per row at
  100 Hz and is converted to the same time constant at other rates); with
  forgetting < 1 the C model is refreshed (``ggrt_online_refresh``) every
  ``--refresh-s`` seconds, outside the timed update + predict (on a robot it runs
  on its own thread; its cost is logged apart);
* ``online_growth``: Python ``partial_fit`` with growth (``max_active = m +
  --extra-active``; the C update has no growth), forgetting the last
  ``--forgetting`` value, 100 Hz only;
* ``online_python``: Python ``partial_fit`` without growth (not in the default
  conditions; the run before the C binding used it);
* ``refit``: the reference, a model fitted offline on rows logged with the payload
  (one pass of every path under ``no_adaptation``);
* ``issgpr``: the peer, incremental sparse-spectrum GP regression
  (``benchmarks/ssgpr.py``) started from the same training rows and updated on the
  same stream.

Each row of the stream is formed one control period late: the encoder-quantised
position (sensing model), the simulator's exact velocity at the cycle (the one the
PD feedback uses; a PR2 would estimate it by filtered differences, which this
stream does not model), the acceleration as the difference of those velocities
over the period, and the logged effort (the applied torque plus the sensing
model's bias and noise). Every controller starts each path from the fitted model (the online
state does not carry over between paths).

Outputs in ``--out``: ``payload_rmse.csv`` (per path, rate, controller: RMSE of the
first and the last lap, recovery time), ``payload_rmse_over_time.csv`` (sliding
window), ``payload_latency.csv`` (update + predict per control cycle),
``payload_rmse.png``, ``summary.json``.

Tiny run (CI; fits its own tiny model unless --model is given)::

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
from .control import LOW_KD, LOW_KP, steps_per_cycle
from .options import check_out_folder
from .sensing import SensingModel
from .trajectories import SHAPES, JointTrajectory, make_trajectory

CONDITIONS = ("no_adaptation", "online", "online_growth", "refit", "issgpr", "online_python")
DEFAULT_CONDITIONS = ("no_adaptation", "online", "online_growth", "refit", "issgpr")
SLOW_CONDITIONS = ("online_growth", "online_python", "issgpr")
"""Run at 100 Hz only: their update costs tens to hundreds of ms per row in Python."""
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
        self._c = None if update else _c_predictor(self.model)

    def feedforward(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torques (7,) for one desired state."""
        x = self._x
        x[0, :7], x[0, 7:14], x[0, 14:] = q, qd, qdd
        if self._c is not None:
            return self._c.predict(x[0]) * self.y_scale
        return self.model.predict(x)[0] * self.y_scale

    def observe(self, x: np.ndarray, tau: np.ndarray) -> None:
        """One measured row: ``x`` (21,), logged torques ``tau`` (7,)."""
        if self.update:
            self.model.partial_fit(x[None, :], (tau / self.y_scale)[None, :])


def _c_predictor(model):
    """The C predictor of ``model``'s mean, or None when the C library is not built."""
    import tempfile

    from greedygp.realtime import RealtimePredictor, RealtimeUnavailableError

    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.ggp"
            model.save(path, include_variance=False)
            return RealtimePredictor.from_bytes(path.read_bytes())
    except RealtimeUnavailableError:
        return None


class OnlineC:
    """Feed-forward from the C online update, one fused update + predict per cycle.

    ``observe`` keeps the measured row; the next ``feedforward`` applies it and
    predicts at the desired state in one ``ggrt_online_step`` (the solve with the
    updated factor runs inside the update's sweep), so the loop's update time is
    ~0 and its predict time is the update + predict.

    Parameters
    ----------
    model : greedygp.SparseGPRegressor
        Fitted; its file is loaded into the C library (exclusive mode).
    forgetting : float
        Per row, in (0, 1].
    refresh_every : int
        Control cycles between two ``refresh`` calls (forgetting < 1).
    y_scale : ndarray of shape (7,) or None
    """

    def __init__(self, model, forgetting: float, refresh_every: int,
                 y_scale: np.ndarray | None = None) -> None:
        from greedygp.realtime_online import RealtimeOnlineModel

        self.online = RealtimeOnlineModel.from_model(model, forgetting=forgetting, readers=0)
        self.y_scale = np.ones(7) if y_scale is None else np.asarray(y_scale, float)
        self.refresh_every = max(1, int(refresh_every))
        self.refresh_s: list[float] = []
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._cycles = 0
        self._xp = np.empty(21)

    def observe(self, x: np.ndarray, tau: np.ndarray) -> None:
        self._pending = (np.array(x, float), np.asarray(tau, float) / self.y_scale)

    def feedforward(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        xp = self._xp
        xp[:7], xp[7:14], xp[14:] = q, qd, qdd
        if self._pending is None:
            return self.online.predict(xp) * self.y_scale
        x, y = self._pending
        self._pending = None
        self._cycles += 1
        return self.online.step(x, y, xp) * self.y_scale

    def background(self) -> None:
        """The refresh (forgetting < 1), every ``refresh_every`` cycles; untimed in the
        loop, its CPU time kept in ``refresh_s``."""
        if self.online.forgetting < 1.0 and self._cycles >= self.refresh_every:
            self._cycles = 0
            t0 = time.thread_time()
            self.online.refresh()
            self.refresh_s.append(time.thread_time() - t0)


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
    cpu_s : ndarray of shape (c,)
        Thread CPU time of update + feed-forward per cycle, s (the cost without the
        time the process was descheduled on a busy machine).
    max_abs_torque : float
    """

    t: np.ndarray
    error: np.ndarray
    rows_X: np.ndarray
    rows_tau: np.ndarray
    predict_s: np.ndarray
    update_s: np.ndarray
    cpu_s: np.ndarray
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
    background: Callable[[], None] | None = None,
) -> AdaptiveRun:
    """Track ``traj`` with ``feedforward + low-gain PD``, feeding ``observe`` each cycle.

    Same control law, counterbalance, clamping and zero-order hold as
    :func:`examples.pr2.control.run_tracking`; ``observe(x, tau_logged)`` gets the
    row of the previous control cycle (module doc) before the next feed-forward.
    ``background()``, when given, runs after each cycle's torque, untimed (work a
    robot would do on another thread).
    """
    sensing = sensing or SensingModel()
    rng = np.random.default_rng(seed)
    n_hold = steps_per_cycle(rate_hz)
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
    rows_X, rows_tau, predict_s, update_s, cpu_s = [], [], [], [], []
    tau = np.zeros(7)
    pending = None  # (q_measured, qd, tau_logged) of the previous cycle
    max_tau = 0.0
    for s in range(n_settle + n_run):
        if s % n_hold == 0:
            qd_now = d.qvel.copy()
            c0 = time.thread_time()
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
            dt_cpu = time.thread_time() - c0
            if s >= n_settle:
                predict_s.append(dt_predict)
                update_s.append(dt_update)
                cpu_s.append(dt_cpu)
            fb = LOW_KP * (q_ref[s] - d.qpos) + LOW_KD * (v_ref[s] - d.qvel)
            tau = np.clip(ff + fb, -lim, lim)
            tau_logged = sensing.measure_torque(tau[None, :], rng)[0]
            pending = (sensing.quantize(d.qpos.copy()[None, :])[0], qd_now, tau_logged)
            if background is not None:
                background()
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
        predict_s=np.array(predict_s), update_s=np.array(update_s), cpu_s=np.array(cpu_s),
        max_abs_torque=max_tau,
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
    p.add_argument("--tiny", action="store_true",
                   help="short paths and, without --model, a tiny model fitted here (CI)")
    p.add_argument("--model", type=Path, default=None,
                   help="fitted model file (.ggp; required unless --tiny, used with it too)")
    p.add_argument("--train-data", type=Path, default=None,
                   help="the model's training data (.npz of examples.pr2.collect), for I-SSGPR")
    p.add_argument("--signals", default="measured", choices=("measured", "truth"))
    p.add_argument("--payload-kg", type=float, default=1.5)
    p.add_argument("--rates", type=float, nargs="+", default=[100.0])
    p.add_argument("--forgetting", type=float, nargs="+", default=[0.998],
                   help="per row at 100 Hz (same time constant at other rates); one "
                        "online controller per value")
    p.add_argument("--refresh-s", type=float, default=0.1,
                   help="seconds between two refreshes of the C model (forgetting < 1)")
    p.add_argument("--extra-active", type=int, default=50, help="growth budget above m")
    p.add_argument("--issgpr-frequencies", type=int, default=None,
                   help="I-SSGPR's random features (default 200; 40 with --tiny)")
    p.add_argument("--issgpr-rows", type=int, default=20000,
                   help="training rows the peer is fitted on (the first ones)")
    p.add_argument("--laps", type=int, default=None,
                   help="laps per path (default 3; 2 with --tiny)")
    p.add_argument("--period", type=float, default=None,
                   help="seconds per lap, 1.5x for the star (default 4; 1.5 with --tiny)")
    p.add_argument("--window", type=float, default=1.0, help="sliding RMSE window, s")
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    p.add_argument("--conditions", nargs="+", default=list(DEFAULT_CONDITIONS),
                   choices=CONDITIONS)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    # --tiny sets the defaults only: a value given beside it is used
    for name, small, full in (("laps", 2, 3), ("period", 1.5, 4.0),
                              ("issgpr_frequencies", 40, 200)):
        if getattr(a, name) is None:
            setattr(a, name, small if a.tiny else full)
    for name in ("laps", "issgpr_frequencies", "issgpr_rows"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be positive")
    for name in ("period", "window", "refresh_s"):
        if not (math.isfinite(getattr(a, name)) and getattr(a, name) > 0):
            p.error(f"--{name.replace('_', '-')} must be a positive number of seconds")
    if a.extra_active < 0:
        p.error("--extra-active must be non-negative")
    if not (math.isfinite(a.payload_kg) and a.payload_kg >= 0):
        p.error("--payload-kg must be a finite number >= 0")
    for rate in a.rates:
        try:
            steps_per_cycle(rate)
        except ValueError:
            p.error(f"--rates: {rate:g} Hz does not divide the 1 kHz physics rate")
    check_out_folder(p, a.out)
    if a.model is None and not a.tiny:
        p.error("--model is required unless --tiny")
    if not all(0.0 < f <= 1.0 for f in a.forgetting):
        p.error("--forgetting values must be in (0, 1]")
    return a


def forgetting_at(rate_hz: float, forgetting_100hz: float) -> float:
    """The per-row forgetting at ``rate_hz`` with the time constant that
    ``forgetting_100hz`` has at 100 Hz."""
    return float(forgetting_100hz ** (100.0 / rate_hz))


def _tiny_model(arm: Pr2Arm, seed: int):
    import greedygp

    from .collect import collect

    data = collect(arm, 600, seed=seed, sensing=SensingModel(), progress=False, desc="tiny")
    model = greedygp.SparseGPRegressor(n_active=30, n_em_iter=1, m_step_iter=3, batch_size=8,
                                       random_state=seed)
    return model.fit(data.inputs("measured"), data.targets("measured")), data


def _controller(cond: str, f100: float | None, rate: float, model, m: int, y_scale, runs: dict,
                loaded: Pr2Arm, traj: JointTrajectory, base: Adaptive, peer, a):
    """The controller of one condition (None when it cannot run: no I-SSGPR data)."""
    import greedygp

    if cond == "no_adaptation":
        return Adaptive(model, update=False, y_scale=y_scale)
    if cond == "online":
        assert f100 is not None
        refresh_every = max(1, int(round(a.refresh_s * rate)))
        return OnlineC(model, forgetting_at(rate, f100), refresh_every, y_scale)
    if cond == "online_python":
        return Adaptive(model, update=True, y_scale=y_scale,
                        forgetting=forgetting_at(rate, a.forgetting[-1]))
    if cond == "online_growth":
        return Adaptive(model, update=True, y_scale=y_scale,
                        forgetting=forgetting_at(rate, a.forgetting[-1]),
                        max_active=m + a.extra_active)
    if cond == "refit":
        stream = runs.get("no_adaptation") or run_adaptive(
            loaded, traj, base.feedforward, None, rate_hz=rate, seed=a.seed)
        refit = greedygp.SparseGPRegressor(
            n_active=min(m, len(stream.rows_X)), n_em_iter=3, m_step_iter=5, batch_size=8,
            random_state=a.seed)
        refit.fit(stream.rows_X, stream.rows_tau / (1.0 if y_scale is None else y_scale))
        return Adaptive(refit, update=False, y_scale=y_scale)
    return None if peer is None else peer.snapshot()


def _record(name: str, run: AdaptiveRun, ctrl, shape: str, rate: float, traj: JointTrajectory,
            reference_rmse: float, a, curves: dict, summary_rows: list, lat_rows: list,
            time_rows: list) -> None:
    """Append one run's RMSE, recovery and latency rows, and print a line."""
    rmse_t = sliding_rmse(run.t, run.error, a.window)
    curves[(shape, rate, name)] = (run.t, rmse_t)
    lap = traj.duration / a.laps
    first = run.error[run.t < lap]
    last = run.error[run.t >= traj.duration - lap]
    rec = recovery_time(run.t, rmse_t, RECOVERY_FACTOR * reference_rmse, a.window)
    total = run.predict_s + run.update_s
    forgetting = getattr(getattr(ctrl, "online", None), "forgetting", None)
    if forgetting is None:
        forgetting = getattr(getattr(ctrl, "model", None), "forgetting", None)
    summary_rows.append([
        shape, rate, name, a.payload_kg, reference_rmse,
        float(np.sqrt(np.mean(run.error**2))), float(np.sqrt(np.mean(first**2))),
        float(np.sqrt(np.mean(last**2))), rec, run.max_abs_torque,
        "" if forgetting is None else float(forgetting)])
    refresh = np.array(getattr(ctrl, "refresh_s", []), float)
    lat_rows.append([
        shape, rate, name, len(total), float(np.median(run.predict_s) * 1e3),
        float(np.median(run.update_s) * 1e3), float(np.median(total) * 1e3),
        float(np.percentile(total, 99) * 1e3), float(total.max() * 1e3),
        float(np.median(run.cpu_s) * 1e3), float(np.percentile(run.cpu_s, 99) * 1e3),
        len(refresh), float(np.median(refresh) * 1e3) if refresh.size else ""])
    step = max(1, int(round(0.05 / SIM_DT)))
    for ti, ri in zip(run.t[::step], rmse_t[::step], strict=True):
        time_rows.append([shape, rate, name, float(ti), float(ri)])
    print(f"[payload] {shape:6s} {rate:6g} Hz {name:14s} RMSE "
          f"{summary_rows[-1][5] * 1e3:7.2f} mm (no payload {reference_rmse * 1e3:.2f}), "
          f"last lap {summary_rows[-1][7] * 1e3:7.2f} mm, recovered at {rec:.2f} s, "
          f"update+predict p99 {lat_rows[-1][7]:.2f} ms wall, {lat_rows[-1][10]:.3f} ms CPU",
          flush=True)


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
    if a.model is None:  # --tiny (the parser requires --model otherwise)
        model, data = _tiny_model(arm, a.seed)
    else:  # also with --tiny: it sets defaults only, and an explicit --model was ignored
        model = greedygp.load(a.model)
        n_outputs = np.atleast_1d(model.n_active_).size
        if model.n_features_in_ != 21 or n_outputs != 7:
            raise ValueError(
                f"--model {a.model} is not a PR2 arm model (it has {model.n_features_in_} "
                f"inputs and {n_outputs} outputs, not [q, qd, qdd] = 21 and 7 torques): "
                "give the model.ggp of examples.pr2.run")
        if getattr(model, "_prior_mean_required", False):
            # its file holds the GP of the residual tau - f(X) only; the controllers here
            # would have failed in the first cycle, telling the user to pass prior_mean=f,
            # which this command has no option for
            raise ValueError(
                f"--model {a.model} was fitted with the rigid-body prior mean "
                "(examples.pr2.run --prior-mean) and predicts only the residual; the "
                "payload experiment runs the plain GP: give model.ggp or model_truth.ggp")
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
                if rate != 100.0 and cond in SLOW_CONDITIONS:
                    continue
                controllers = [(cond, None)]
                if cond == "online":
                    controllers = [
                        ("online" if len(a.forgetting) == 1 else f"online_f{f:g}", f)
                        for f in a.forgetting
                    ]
                for name, f100 in controllers:
                    ctrl = _controller(cond, f100, rate, model, m, y_scale, runs, loaded, traj,
                                       base, peer, a)
                    if ctrl is None:
                        continue
                    run = run_adaptive(loaded, traj, ctrl.feedforward,
                                       getattr(ctrl, "observe", None), rate_hz=rate,
                                       seed=a.seed, background=getattr(ctrl, "background", None))
                    runs[name] = run
                    _record(name, run, ctrl, shape, rate, traj, reference_rmse, a, curves,
                            summary_rows, lat_rows, time_rows)
    _write_csv(a.out / "payload_rmse.csv",
               ["trajectory", "rate_hz", "controller", "payload_kg", "no_payload_rmse_m",
                "rmse_m", "rmse_first_lap_m", "rmse_last_lap_m", "recovery_time_s",
                "max_abs_torque_nm", "forgetting_per_row"], summary_rows)
    _write_csv(a.out / "payload_rmse_over_time.csv",
               ["trajectory", "rate_hz", "controller", "t_s", "sliding_rmse_m"], time_rows)
    _write_csv(a.out / "payload_latency.csv",
               ["trajectory", "rate_hz", "controller", "cycles", "predict_median_ms",
                "update_median_ms", "total_median_ms", "total_p99_ms", "total_max_ms",
                "cpu_median_ms", "cpu_p99_ms", "refreshes", "refresh_cpu_median_ms"],
               lat_rows)
    from greedygp._machine import machine_info

    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "machine": machine_info(("numpy", "scipy", "scikit-learn", "mujoco",
                                        "example-robot-data", "greedygp")), "m": m,
               "wall_time_s": time.perf_counter() - t_start}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plot(a.out / "payload_rmse.png", curves, summary_rows, a)
    return summary


def _plot(path: Path, curves: dict, summary_rows: list, a: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(s, r) for s, r, _ in curves})
    names = list(dict.fromkeys(name for _, _, name in curves))
    fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.6 * len(keys)), squeeze=False)
    for ax, (shape, rate) in zip(axes[:, 0], keys, strict=True):
        for cond in names:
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
