"""Feed-forward + PD tracking control of the simulated PR2 arm (paper Fig. 4a).

The control law is ``tau = tau_ff(q_d, qd_d, qdd_d) + Kp (q_d - q) + Kd (qd_d - qd)``,
clamped to the effort limits and held constant over one control period
(zero-order hold); the physics runs at 1 kHz, the controller at 100 Hz (the
paper) or 1 kHz.  ``tau_ff`` is any callable mapping the desired state to 7
torques: the learned sparse-GP model, a rigid-body model, or nothing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .arm import SIM_DT, Pr2Arm, inverse_dynamics
from .trajectories import JointTrajectory

#: Low feedback gains (compliant), Nm/rad and Nm s/rad.
LOW_KP = np.array([60.0, 60.0, 30.0, 30.0, 8.0, 8.0, 4.0])
LOW_KD = np.array([6.0, 6.0, 2.0, 2.0, 0.4, 0.4, 0.2])
HIGH_FACTOR = 4.0
"""High-gain PD uses ``HIGH_FACTOR`` times the low gains (paper: about 4x)."""

Feedforward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class InverseDynamicsFeedforward:
    """Feed-forward from a MuJoCo model's inverse dynamics.

    Parameters
    ----------
    arm : Pr2Arm
        The model to invert (the nominal rigid-body model, or the true arm for
        a "perfect" feed-forward).
    """

    def __init__(self, arm: Pr2Arm) -> None:
        self.arm = arm
        self._data = mujoco.MjData(arm.model)

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torques, shape (7,), for one desired state (each shape (7,))."""
        return inverse_dynamics(self.arm, q, qd, qdd, data=self._data)


@dataclass
class Push:
    """An external force on the tool: constant with 0.1 s raised-cosine edges.

    Attributes
    ----------
    force : ndarray, shape (3,)
        World-frame force, N.
    t_start, duration : float
        Seconds from the start of the trajectory.
    """

    force: np.ndarray
    t_start: float
    duration: float
    edge: float = 0.1

    def __post_init__(self) -> None:
        # a NaN or inf force made MuJoCo reset the simulation mid-run (a warning only),
        # and the run's logs then looked like a large, finite deflection
        self.force = np.asarray(self.force, dtype=np.float64)
        if self.force.shape != (3,) or not np.all(np.isfinite(self.force)):
            raise ValueError(f"push force must be 3 finite numbers (N), got {self.force}")
        if not (math.isfinite(self.t_start) and math.isfinite(self.duration)
                and self.duration > 0 and math.isfinite(self.edge) and self.edge >= 0):
            raise ValueError("push t_start must be finite, duration positive and edge >= 0 "
                             f"(s), got {self.t_start}, {self.duration}, {self.edge}")

    def magnitude(self, t: float) -> float:
        """Envelope in [0, 1] at time ``t``."""
        u = t - self.t_start
        if u <= 0 or u >= self.duration:
            return 0.0
        e = min(self.edge, self.duration / 2)
        if u < e:
            return 0.5 - 0.5 * math.cos(math.pi * u / e)
        if u > self.duration - e:
            return 0.5 - 0.5 * math.cos(math.pi * (self.duration - u) / e)
        return 1.0


@dataclass
class TrackingResult:
    """Logs of one closed-loop run.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Physics-step times, s (1 kHz).
    x, x_des : ndarray, shape (n, 3)
        Executed and desired tool positions, m.
    q, q_des : ndarray, shape (n, 7)
    tau : ndarray, shape (n, 7)
        Applied (clamped) torques, Nm.
    tau_ff, tau_fb : ndarray, shape (n_cycles, 7)
        Feed-forward and feedback parts at each control cycle, Nm.
    ff_latency_s : ndarray, shape (n_cycles,)
        Wall-clock time of each feed-forward evaluation, s (empty without one).
    push : ndarray, shape (n,)
        Push envelope (0 when no push).
    """

    t: np.ndarray
    x: np.ndarray
    x_des: np.ndarray
    q: np.ndarray
    q_des: np.ndarray
    tau: np.ndarray
    tau_ff: np.ndarray
    tau_fb: np.ndarray
    ff_latency_s: np.ndarray
    push: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def rmse_xyz(self) -> np.ndarray:
        """Task-space RMSE per axis, shape (3,), m."""
        return np.sqrt(np.mean((self.x - self.x_des) ** 2, axis=0))

    def rmse_joint(self) -> np.ndarray:
        """Joint-space RMSE, shape (7,), rad."""
        return np.sqrt(np.mean((self.q - self.q_des) ** 2, axis=0))

    def ff_share(self) -> np.ndarray:
        """Percentage of total torque from the feed-forward, per joint, shape (7,).

        ``100 * sum|tau_ff| / (sum|tau_ff| + sum|tau_fb|)`` over the control cycles.
        """
        a = np.abs(self.tau_ff).sum(axis=0)
        b = np.abs(self.tau_fb).sum(axis=0)
        return 100.0 * a / np.maximum(a + b, 1e-300)


def steps_per_cycle(rate_hz: float) -> int:
    """Physics steps per control cycle; the rate must divide the 1 kHz physics rate
    (``ValueError`` otherwise, also for a rate that is not a positive number)."""
    ratio = 1.0 / (rate_hz * SIM_DT) if np.isfinite(rate_hz) and rate_hz > 0 else 0.0
    n_hold = int(round(ratio))
    if n_hold < 1 or abs(ratio - n_hold) > 1e-9:
        raise ValueError(f"rate_hz={rate_hz} must divide the 1 kHz physics rate")
    return n_hold


def _control_torque(
    feedforward: Feedforward | None, kp: np.ndarray, kd: np.ndarray, lim: np.ndarray,
    q_des: np.ndarray, v_des: np.ndarray, ades: np.ndarray, d: mujoco.MjData,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One control cycle: ``(tau, tau_ff, tau_fb, feed-forward seconds)``, torques shape (7,).

    ``tau = clip(tau_ff + Kp (q_d - q) + Kd (qd_d - qd))`` at the effort limits;
    the feed-forward's wall time is measured around its call alone.
    """
    if feedforward is not None:
        t0 = time.perf_counter()
        ff = np.asarray(feedforward(q_des, v_des, ades), dtype=np.float64)
        elapsed = time.perf_counter() - t0
    else:
        ff, elapsed = np.zeros(7), 0.0
    fb = kp * (q_des - d.qpos) + kd * (v_des - d.qvel)
    return np.clip(ff + fb, -lim, lim), ff, fb, elapsed


def _apply_counterbalance(arm: Pr2Arm, d: mujoco.MjData) -> None:
    """The passive counterbalance torque on shoulder lift and upper-arm roll (``cb_coef``)."""
    lift, roll = d.qpos[1], d.qpos[2]
    cl, sl, cr, sr = math.cos(lift), math.sin(lift), math.cos(roll), math.sin(roll)
    feats = (1.0, cl, sl, cr, sr, cl * cr, cl * sr, sl * cr, sl * sr)
    cb = arm.cb_coef
    d.qfrc_applied[1] = sum(c * f for c, f in zip(cb[0], feats, strict=True))
    d.qfrc_applied[2] = sum(c * f for c, f in zip(cb[1], feats, strict=True))


def _apply_push(arm: Pr2Arm, d: mujoco.MjData, push: Push, t: float) -> float:
    """The push's force at the tool site (as force and torque on the tool body); its envelope."""
    env = push.magnitude(t)
    F = env * np.asarray(push.force, dtype=np.float64)
    body, site = arm.tool_body, arm.tool_site
    r = d.site_xpos[site] - d.xipos[body]
    d.xfrc_applied[body, :3] = F
    d.xfrc_applied[body, 3:] = np.cross(r, F)
    return env


def run_tracking(
    arm: Pr2Arm,
    traj: JointTrajectory,
    kp: np.ndarray,
    kd: np.ndarray,
    feedforward: Feedforward | None = None,
    *,
    rate_hz: float = 100.0,
    settle_s: float = 1.0,
    push: Push | None = None,
) -> TrackingResult:
    """Simulate tracking of ``traj`` with ``tau_ff + PD``.

    Before the logged run the arm starts at rest at ``q_d(0)`` and is held
    there by the same controller for ``settle_s`` (unlogged), so the start is
    the controller's own steady state.

    Parameters
    ----------
    arm : Pr2Arm
        The simulated (true) arm.
    traj : JointTrajectory
    kp, kd : ndarray, shape (7,)
        PD gains.
    feedforward : callable, optional
        ``(q_d, qd_d, qdd_d) -> tau_ff``, each shape (7,).
    rate_hz : float
        Control rate; must divide 1000 Hz (e.g. 100 or 1000).
    settle_s : float
        Settling time before the trajectory, s.
    push : Push, optional
        External force on the tool during the run.

    Returns
    -------
    TrackingResult
    """
    kp = np.asarray(kp, dtype=np.float64)
    kd = np.asarray(kd, dtype=np.float64)
    if kp.shape != (7,) or kd.shape != (7,):
        raise ValueError("kp and kd must have shape (7,)")
    n_hold = steps_per_cycle(rate_hz)
    m = arm.model
    d = mujoco.MjData(m)
    n_settle = int(round(settle_s / SIM_DT / n_hold)) * n_hold
    n_run = int(round(traj.duration / SIM_DT)) + 1
    n_total = n_settle + n_run
    # desired states at every physics step (the planner's output)
    t_all = (np.arange(n_total) - n_settle) * SIM_DT
    q_ref, v_ref, a_ref = traj(t_all)  # desired position, velocity, acceleration
    n_cycles = len(range(0, n_total, n_hold))
    log_tau_ff = np.zeros((n_cycles, 7))
    log_tau_fb = np.zeros((n_cycles, 7))
    lat = np.zeros(n_cycles) if feedforward is not None else np.zeros(0)
    x = np.empty((n_run, 3))
    q_log = np.empty((n_run, 7))
    tau_log = np.empty((n_run, 7))
    push_log = np.zeros(n_run)
    mujoco.mj_resetData(m, d)
    d.qpos[:] = q_ref[0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    tau = np.zeros(7)
    ci = 0
    for s in range(n_total):
        if s % n_hold == 0:
            tau, log_tau_ff[ci], log_tau_fb[ci], elapsed = _control_torque(
                feedforward, kp, kd, arm.effort_limit, q_ref[s], v_ref[s], a_ref[s], d)
            if lat.size:
                lat[ci] = elapsed
            ci += 1
        _apply_counterbalance(arm, d)
        env = _apply_push(arm, d, push, t_all[s]) if push is not None else 0.0
        d.ctrl[:] = tau
        if s >= n_settle:
            i = s - n_settle
            q_log[i] = d.qpos
            tau_log[i] = tau
            push_log[i] = env
        mujoco.mj_step(m, d)
        if s >= n_settle:
            x[s - n_settle] = d.site_xpos[arm.tool_site]  # kinematics of the pre-step state
    q_des = q_ref[n_settle:]
    first_logged = n_settle // n_hold
    return TrackingResult(
        t=t_all[n_settle:],
        x=x,
        x_des=_fk(arm, q_des),
        q=q_log,
        q_des=q_des,
        tau=tau_log,
        tau_ff=log_tau_ff[first_logged:],
        tau_fb=log_tau_fb[first_logged:],
        ff_latency_s=lat[first_logged:] if lat.size else lat,
        push=push_log,
    )


def _fk(arm: Pr2Arm, q: np.ndarray) -> np.ndarray:
    d = mujoco.MjData(arm.model)
    out = np.empty((len(q), 3))
    for i, qi in enumerate(q):
        d.qpos[:] = qi
        mujoco.mj_kinematics(arm.model, d)
        out[i] = d.site_xpos[arm.tool_site]
    return out


__all__ = [
    "HIGH_FACTOR",
    "LOW_KD",
    "LOW_KP",
    "InverseDynamicsFeedforward",
    "Push",
    "TrackingResult",
    "run_tracking",
]
