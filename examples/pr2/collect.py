"""Inverse-dynamics data collection on the simulated PR2 arm.

Smooth random joint motions (sums of sinusoids with random centres, amplitudes,
frequencies and phases, kept inside the joint ranges) are tracked by a PD
controller at 1 kHz; every 10th physics step (100 Hz) one sample is logged:
joint angles ``q``, velocities ``qd``, accelerations ``qdd`` (the acceleration
MuJoCo's forward dynamics computed at that state, i.e. noise-free) and the
applied motor torque ``tau`` (after clamping to the effort limits).

The regression problem is ``tau = f(q, qd, qdd)`` with inputs of dimension 21.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from tqdm.auto import tqdm

from .arm import SIM_DT, Pr2Arm

SAMPLE_HZ = 100
STEPS_PER_SAMPLE = int(round(1.0 / (SAMPLE_HZ * SIM_DT)))

#: PD gains of the data-collection controller (Nm/rad, Nm s/rad).
COLLECT_KP = np.array([150.0, 150.0, 60.0, 60.0, 20.0, 20.0, 15.0])
COLLECT_KD = np.array([12.0, 12.0, 4.0, 4.0, 1.0, 1.0, 0.6])


@dataclass
class Dataset:
    """Logged samples.

    Attributes
    ----------
    q, qd, qdd, tau : ndarray, shape (n, 7)
        Joint angles (rad), velocities (rad/s), accelerations (rad/s^2) and
        applied torques (Nm).
    episode : ndarray of int, shape (n,)
        Index of the random motion each sample came from.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def X(self) -> np.ndarray:
        """Regression inputs ``[q, qd, qdd]``, shape (n, 21)."""
        return np.hstack([self.q, self.qd, self.qdd])

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` file (float64 arrays)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, q=self.q, qd=self.qd, qdd=self.qdd, tau=self.tau, episode=self.episode)

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a file written by :meth:`save`."""
        with np.load(path) as f:
            missing = {"q", "qd", "qdd", "tau", "episode"} - set(f.files)
            if missing:
                raise ValueError(f"{path} is not a PR2 data set: missing {sorted(missing)}")
            return cls(*(np.asarray(f[k]) for k in ("q", "qd", "qdd", "tau", "episode")))


def random_motion(
    arm: Pr2Arm,
    duration: float,
    rng: np.random.Generator,
    *,
    n_harmonics: int = 3,
    f_range: tuple[float, float] = (0.05, 0.5),
    margin: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth random joint trajectory sampled at the physics rate.

    Each joint follows ``c + sum_k a_k sin(2 pi f_k t + phi_k)``; the centre
    ``c`` is uniform over the joint range shrunk by ``margin`` rad and the
    amplitudes are scaled so the motion never leaves the shrunk range.

    Parameters
    ----------
    arm : Pr2Arm
    duration : float
        Seconds.
    rng : numpy Generator
    n_harmonics : int
        Sinusoids per joint.
    f_range : (float, float)
        Frequency range, Hz.
    margin : float
        Distance kept from the joint limits, rad.

    Returns
    -------
    q, qd, qdd : ndarray, shape (n_steps, 7)
        Reference at 1 kHz, ``n_steps = round(duration / SIM_DT)``.
    """
    if duration <= 0:
        raise ValueError("duration must be positive")
    n = int(round(duration / SIM_DT))
    t = np.arange(n) * SIM_DT
    lo = arm.q_range[:, 0] + margin
    hi = arm.q_range[:, 1] - margin
    c = rng.uniform(lo, hi)
    room = np.minimum(c - lo, hi - c)
    # the total amplitude is a random fraction of the room, at least 30 %
    total = room * rng.uniform(0.3, 1.0, size=7)
    w = rng.dirichlet(np.ones(n_harmonics), size=7)  # (7, K)
    a = total[:, None] * w
    f = rng.uniform(*f_range, size=(7, n_harmonics))
    phi = rng.uniform(0, 2 * np.pi, size=(7, n_harmonics))
    om = 2 * np.pi * f
    arg = t[:, None, None] * om[None] + phi[None]  # (n, 7, K)
    q = c + np.sum(a * np.sin(arg), axis=-1)
    qd = np.sum(a * om * np.cos(arg), axis=-1)
    qdd = -np.sum(a * om**2 * np.sin(arg), axis=-1)
    return q, qd, qdd


def collect(
    arm: Pr2Arm,
    n_samples: int,
    *,
    episode_s: float = 10.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "collect",
) -> Dataset:
    """Run random motions until ``n_samples`` 100 Hz samples are logged.

    Parameters
    ----------
    arm : Pr2Arm
        The simulated (true) arm.
    n_samples : int
        Number of samples to log.
    episode_s : float
        Length of one random motion, seconds; each starts from rest-free
        initial conditions equal to its reference (a simulation reset).
    seed : int
        Random seed of the motions.
    progress : bool
        Show a tqdm progress bar.
    desc : str
        Progress bar label.

    Returns
    -------
    Dataset
    """
    if n_samples <= 0:
        raise ValueError("n_samples must be positive")
    rng = np.random.default_rng(seed)
    m = arm.model
    d = mujoco.MjData(m)
    out = {k: np.empty((n_samples, 7)) for k in ("q", "qd", "qdd", "tau")}
    episode = np.empty(n_samples, dtype=np.int64)
    lim = arm.effort_limit
    kp, kd = COLLECT_KP, COLLECT_KD
    cb = arm.cb_coef
    k = 0
    ep = 0
    bar = tqdm(total=n_samples, desc=desc, unit="sample", disable=not progress, smoothing=0.1)
    while k < n_samples:
        need = n_samples - k
        dur = min(episode_s, need * STEPS_PER_SAMPLE * SIM_DT)
        qr, qdr, _ = random_motion(arm, dur, rng)
        pre = qr * kp + qdr * kd  # tau = pre - kp q - kd qd
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qr[0]
        d.qvel[:] = qdr[0]
        n_steps = qr.shape[0]
        qpos, qvel, ctrl, qfrc = d.qpos, d.qvel, d.ctrl, d.qfrc_applied
        for s in range(n_steps):
            lift, roll = qpos[1], qpos[2]
            cl, sl, cr, sr = math.cos(lift), math.sin(lift), math.cos(roll), math.sin(roll)
            feats = (1.0, cl, sl, cr, sr, cl * cr, cl * sr, sl * cr, sl * sr)
            qfrc[1] = sum(c * x for c, x in zip(cb[0], feats, strict=True))
            qfrc[2] = sum(c * x for c, x in zip(cb[1], feats, strict=True))
            tau = pre[s] - kp * qpos - kd * qvel
            np.clip(tau, -lim, lim, out=tau)
            ctrl[:] = tau
            if s % STEPS_PER_SAMPLE == 0 and k < n_samples:
                out["q"][k] = qpos
                out["qd"][k] = qvel
                mujoco.mj_step(m, d)
                # qacc and actuator_force belong to the pre-step state
                out["qdd"][k] = d.qacc
                out["tau"][k] = d.actuator_force
                episode[k] = ep
                k += 1
                bar.update(1)
            else:
                mujoco.mj_step(m, d)
        ep += 1
    bar.close()
    return Dataset(out["q"], out["qd"], out["qdd"], out["tau"], episode)


__all__ = ["COLLECT_KD", "COLLECT_KP", "SAMPLE_HZ", "Dataset", "collect", "random_motion"]
