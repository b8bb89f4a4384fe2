"""Task-space test trajectories (circle, figure-eight, star) and inverse kinematics.

The shapes lie in a vertical plane in front of the robot (the base ``y-z``
plane at the tool's ``x`` in the home posture :data:`HOME_Q`).  Each path is
timed with a smooth start and stop, sampled at 100 Hz, mapped to joint angles
by damped-least-squares IK (position only, 7-DoF redundancy resolved by a
null-space pull towards the previous solution's posture), and interpolated by
a cubic spline, which gives desired joint velocities and accelerations at any
control rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline

from .arm import Pr2Arm

#: Home posture: elbow bent, tool in front of the right shoulder.
HOME_Q = np.array([-0.3, 0.3, -1.2, -1.6, 1.4, -0.9, 0.0])

SHAPES = ("circle", "eight", "star")


@dataclass
class JointTrajectory:
    """A desired trajectory in joint and task space.

    Attributes
    ----------
    name : str
    t : ndarray, shape (n,)
        Knot times, s (100 Hz).
    x : ndarray, shape (n, 3)
        Desired tool positions at the knots, m.
    q : ndarray, shape (n, 7)
        IK solutions at the knots, rad.
    """

    name: str
    t: np.ndarray
    x: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        self._spline = CubicSpline(self.t, self.q, axis=0, bc_type="clamped")

    @property
    def duration(self) -> float:
        """Length, s."""
        return float(self.t[-1])

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired ``(q, qd, qdd)`` at time(s) ``t`` (clamped to the duration).

        Returns
        -------
        q, qd, qdd : ndarray, shape (7,) or (len(t), 7)
        """
        t = np.clip(t, 0.0, self.duration)
        s = self._spline
        return s(t), s(t, 1), s(t, 2)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10u^3 - 15u^4 + 6u^5 on [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)


def shape_path(name: str, t: np.ndarray, *, size: float = 0.12, period: float = 4.0,
               laps: int = 2) -> np.ndarray:
    """Planar shape offsets (y, z) at times ``t``.

    Parameters
    ----------
    name : {"circle", "eight", "star"}
    t : ndarray, shape (n,)
        Times in ``[0, duration(name)]``.
    size : float
        Radius (circle, star tips) or half-width (figure-eight), m.
    period : float
        Seconds per lap.
    laps : int
        Number of laps.

    Returns
    -------
    ndarray, shape (n, 2)
        Offsets from the centre, m; zero at the start and at the end.
    """
    T = period * laps
    if name in ("circle", "eight"):
        # path phase with a 1 s minimum-jerk ramp in and out of constant speed
        ramp = min(1.0, T / 4)
        v = 2 * np.pi * laps / (T - ramp)  # cruise phase rate
        tt = np.clip(t, 0, T)
        phase = np.where(
            tt < ramp, v * ramp * _ramp_int(tt / ramp),
            np.where(tt > T - ramp, v * (T - ramp) - v * ramp * _ramp_int((T - tt) / ramp),
                     v * (tt - ramp / 2)),
        )
        if name == "circle":
            # start at the centre-left point moving up; offset so it starts at 0
            return size * np.stack([np.cos(phase) - 1.0, np.sin(phase)], axis=-1)
        return size * np.stack([np.sin(phase), 0.5 * np.sin(2 * phase)], axis=-1)
    if name == "star":
        ang = np.pi / 2 + np.arange(10) * np.pi / 5
        rad = np.where(np.arange(10) % 2 == 0, size, 0.4 * size)
        verts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)
        verts = np.vstack([np.zeros(2), np.tile(verts, (laps, 1)), verts[:1], np.zeros(2)])
        seg_t = T / (len(verts) - 1)
        tt = np.clip(t, 0, T)
        i = np.minimum((tt / seg_t).astype(int), len(verts) - 2)
        u = _smoothstep(tt / seg_t - i)[:, None]
        return verts[i] * (1 - u) + verts[i + 1] * u
    raise ValueError(f"unknown shape {name!r}; choose from {SHAPES}")


def _ramp_int(u: np.ndarray) -> np.ndarray:
    """Integral of the smoothstep speed ramp, normalised so that _ramp_int(1) = 1/2."""
    u = np.clip(u, 0.0, 1.0)
    # int_0^u (10s^3 - 15s^4 + 6s^5) ds
    return 2.5 * u**4 - 3 * u**5 + u**6


def ik_position(
    arm: Pr2Arm,
    targets: np.ndarray,
    q0: np.ndarray,
    *,
    tol: float = 1e-6,
    max_iter: int = 200,
    damping: float = 1e-4,
    null_gain: float = 0.05,
    min_iter: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Sequential damped-least-squares position IK for the tool site.

    Each target starts from the previous solution; the redundancy is resolved
    by a null-space step towards ``q0``.  Joint ranges are enforced by clipping.

    Parameters
    ----------
    arm : Pr2Arm
    targets : ndarray, shape (n, 3)
        Tool positions, m.
    q0 : ndarray, shape (7,)
        Initial guess and preferred posture.
    tol : float
        Position tolerance, m.
    max_iter : int
        Iterations per target.
    damping : float
        Levenberg-Marquardt damping (m^2).
    null_gain : float
        Null-space step size towards ``q0``.
    min_iter : int
        Iterations with the null-space pull, done on every target even when
        already within ``tol``; later iterations are plain DLS.

    Returns
    -------
    q : ndarray, shape (n, 7)
    err : ndarray, shape (n,)
        Remaining position error per target, m.
    """
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    if targets.shape[1] != 3:
        raise ValueError("targets must be (n, 3)")
    m, d = arm.model, mujoco.MjData(arm.model)
    jacp = np.zeros((3, m.nv))
    q = np.asarray(q0, dtype=np.float64).copy()
    q_pref = q.copy()
    lo, hi = arm.q_range[:, 0], arm.q_range[:, 1]
    out = np.empty((len(targets), 7))
    err = np.empty(len(targets))
    for k, x_t in enumerate(targets):
        for it in range(max_iter):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            e = x_t - d.site_xpos[arm.tool_site]
            # a fixed minimum of iterations keeps the null-space motion smooth
            if it >= min_iter and np.linalg.norm(e) < tol:
                break
            mujoco.mj_jacSite(m, d, jacp, None, arm.tool_site)
            J = jacp
            JJt = J @ J.T + damping * np.eye(3)
            Jpinv = J.T @ np.linalg.inv(JJt)
            dq = Jpinv @ e
            if it < min_iter:  # null-space pull first, then plain DLS converges fast
                dq += null_gain * (np.eye(7) - Jpinv @ J) @ (q_pref - q)
            q = np.clip(q + dq, lo, hi)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        err[k] = np.linalg.norm(x_t - d.site_xpos[arm.tool_site])
        out[k] = q
    return out, err


def make_trajectory(
    arm: Pr2Arm,
    name: str,
    *,
    size: float = 0.12,
    period: float = 4.0,
    laps: int = 2,
    knot_hz: float = 100.0,
    home: np.ndarray = HOME_Q,
) -> JointTrajectory:
    """Build a joint trajectory for one task-space shape.

    Parameters
    ----------
    arm : Pr2Arm
    name : {"circle", "eight", "star"}
    size, period, laps : see :func:`shape_path`
    knot_hz : float
        Rate of the IK knots, Hz.
    home : ndarray, shape (7,)
        Posture whose tool position is the shape's start point.

    Returns
    -------
    JointTrajectory

    Raises
    ------
    RuntimeError
        If IK misses a point by more than 0.1 mm.
    """
    if name not in SHAPES:
        raise ValueError(f"unknown shape {name!r}; choose from {SHAPES}")
    T = period * laps
    t = np.arange(int(round(T * knot_hz)) + 1) / knot_hz
    d = mujoco.MjData(arm.model)
    d.qpos[:] = home
    mujoco.mj_kinematics(arm.model, d)
    x0 = d.site_xpos[arm.tool_site].copy()
    off = shape_path(name, t, size=size, period=period, laps=laps)
    x = np.repeat(x0[None], len(t), axis=0)
    x[:, 1] += off[:, 0]
    x[:, 2] += off[:, 1]
    q, err = ik_position(arm, x, home)
    if err.max() > 1e-4:
        raise RuntimeError(f"IK for {name} misses by {err.max() * 1e3:.3f} mm")
    return JointTrajectory(name=name, t=t, x=x, q=q)


__all__ = ["HOME_Q", "SHAPES", "JointTrajectory", "ik_position", "make_trajectory", "shape_path"]
