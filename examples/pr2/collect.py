"""Inverse-dynamics data collection on the simulated PR2 arm.

Smooth random joint motions (sums of sinusoids with random centres, amplitudes,
frequencies and phases, kept inside the joint ranges) are tracked by a PD
controller at 1 kHz. Two versions of every signal are kept:

* the **simulator truth**: joint angles ``q``, velocities ``qd``, the
  acceleration ``qdd`` MuJoCo's forward dynamics computed at that state, and the
  applied motor torque ``tau`` (after clamping to the effort limits);
* the **measurements** a PR2 would log (:mod:`examples.pr2.sensing`): encoder
  positions quantised and read at 1 kHz, velocities and accelerations from
  filtered finite differences of those positions over the whole episode, and
  the logged effort with actuator noise and bias.

Every 10th physics step (100 Hz) is one sample. The regression problem is
``tau = f(q, qd, qdd)`` with inputs of dimension 21, learned from the measured
signals by default.
"""

from __future__ import annotations

import math
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from tqdm.auto import tqdm

from .arm import SIM_DT, Pr2Arm
from .sensing import SensingModel

SAMPLE_HZ = 100
STEPS_PER_SAMPLE = int(round(1.0 / (SAMPLE_HZ * SIM_DT)))
SIGNALS = ("measured", "truth")
"""What a model can be learned from: the PR2's measurements or the simulator truth."""
_MEASURED = ("q_meas", "qd_meas", "qdd_meas", "tau_meas")

#: PD gains of the data-collection controller (Nm/rad, Nm s/rad).
COLLECT_KP = np.array([150.0, 150.0, 60.0, 60.0, 20.0, 20.0, 15.0])
COLLECT_KD = np.array([12.0, 12.0, 4.0, 4.0, 1.0, 1.0, 0.6])


@dataclass
class Dataset:
    """Logged samples: the simulator truth and, optionally, the PR2 measurements.

    Attributes
    ----------
    q, qd, qdd, tau : ndarray, shape (n, 7)
        Simulator truth: joint angles (rad), velocities (rad/s), accelerations
        (rad/s^2) and applied torques (Nm).
    episode : ndarray of int, shape (n,)
        Index of the random motion each sample came from.
    q_meas, qd_meas, qdd_meas, tau_meas : ndarray, shape (n, 7), or None
        The same signals as the sensing model measures them (``None`` when the
        data were collected without one).
    sensing : str or None
        The sensing model's parameters as JSON (:meth:`SensingModel.to_json`).
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    episode: np.ndarray
    q_meas: np.ndarray | None = None
    qd_meas: np.ndarray | None = None
    qdd_meas: np.ndarray | None = None
    tau_meas: np.ndarray | None = None
    sensing: str | None = None

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def has_measurements(self) -> bool:
        """Whether the measured signals are present."""
        return self.q_meas is not None

    @property
    def X(self) -> np.ndarray:
        """Regression inputs from the simulator truth ``[q, qd, qdd]``, shape (n, 21)."""
        return np.hstack([self.q, self.qd, self.qdd])

    def inputs(self, signals: str) -> np.ndarray:
        """Regression inputs ``[q, qd, qdd]``, shape (n, 21), measured or true."""
        if signals == "truth":
            return self.X
        self._require_measured(signals)
        return np.hstack([self.q_meas, self.qd_meas, self.qdd_meas])

    def targets(self, signals: str) -> np.ndarray:
        """Torques, shape (n, 7): the logged effort (``"measured"``) or the applied torque."""
        if signals == "truth":
            return self.tau
        self._require_measured(signals)
        return self.tau_meas

    def _require_measured(self, signals: str) -> None:
        if signals not in SIGNALS:
            raise ValueError(f"signals must be one of {SIGNALS}, got {signals!r}")
        if not self.has_measurements:
            raise ValueError("this data set was collected without a sensing model")

    def head(self, n: int) -> Dataset:
        """The first ``n`` samples."""
        cut = {k: (None if v is None else v[:n]) for k, v in self._arrays().items()}
        return Dataset(**cut, sensing=self.sensing)

    def _arrays(self) -> dict:
        names = ("q", "qd", "qdd", "tau", "episode", *_MEASURED)
        return {k: getattr(self, k) for k in names}

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` file (float64 arrays; the sensing parameters as JSON).

        The file is written beside ``path`` and renamed into place, so a run
        interrupted while saving leaves no truncated cache behind.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: v for k, v in self._arrays().items() if v is not None}
        if self.sensing is not None:
            arrays["sensing"] = np.array(self.sensing)
        tmp = path.with_name(f".{path.name}.partial")
        try:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a file written by :meth:`save`."""
        with np.load(path) as f:
            missing = {"q", "qd", "qdd", "tau", "episode"} - set(f.files)
            if missing:
                raise ValueError(f"{path} is not a PR2 data set: missing {sorted(missing)}")
            arrays = {k: np.asarray(f[k]) for k in ("q", "qd", "qdd", "tau", "episode")}
            present = [k for k in _MEASURED if k in f.files]
            if present and len(present) != len(_MEASURED):
                raise ValueError(f"{path} has only some measured signals: {present}")
            for k in present:
                arrays[k] = np.asarray(f[k])
            sensing = str(f["sensing"]) if "sensing" in f.files else None
        return cls(**arrays, sensing=sensing)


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
    sensing: SensingModel | None = None,
    edge_s: float = 0.25,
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
        Length of one random motion, seconds; each starts from initial
        conditions equal to its reference (a simulation reset).
    seed : int
        Random seed of the motions (the torque noise uses ``sensing.seed + seed``).
    sensing : SensingModel, optional
        When given, the measured signals are computed from each episode's 1 kHz
        record and stored beside the truth, and the first and last ``edge_s``
        of every episode are dropped (from both), where the zero-phase filters
        start from a single noisy sample.
    edge_s : float
        Seconds dropped at each end of an episode when ``sensing`` is given.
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
    if sensing is not None and not 0 <= 4 * edge_s < episode_s:
        raise ValueError("edge_s must be non-negative and less than a quarter of episode_s")
    rng = np.random.default_rng(seed)
    noise_rng = None if sensing is None else np.random.default_rng(sensing.seed + seed)
    m = arm.model
    d = mujoco.MjData(m)
    names = ("q", "qd", "qdd", "tau")
    out = {k: np.empty((n_samples, 7)) for k in names}
    meas = {k: np.empty((n_samples, 7)) for k in names} if sensing is not None else None
    episode = np.empty(n_samples, dtype=np.int64)
    lim = arm.effort_limit
    kp, kd = COLLECT_KP, COLLECT_KD
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = map(float, arm.cb_coef[0])
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = map(float, arm.cb_coef[1])
    if not (np.all(m.actuator_forcelimited) and np.allclose(m.actuator_forcerange[:, 1], lim)):
        raise ValueError("the arm's actuators must clamp their force to the effort limits")
    k = 0
    ep = 0
    edge = 0 if sensing is None else int(round(edge_s / SIM_DT))
    # the filters of the sensing model need a few dozen samples per episode
    min_s = 0.1
    bar = tqdm(total=n_samples, desc=desc, unit="sample", disable=not progress, smoothing=0.1)
    while k < n_samples:
        need = n_samples - k
        dur = max(min(episode_s, need * STEPS_PER_SAMPLE * SIM_DT + 2 * edge * SIM_DT),
                  min_s + 2 * edge * SIM_DT)
        qr, qdr, _ = random_motion(arm, dur, rng)
        pre = qr * kp + qdr * kd  # tau = pre - kp q - kd qd
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qr[0]
        d.qvel[:] = qdr[0]
        n_steps = qr.shape[0]
        rec = {key: np.empty((n_steps, 7)) for key in names}
        rq, rqd, rqdd, rtau = rec["q"], rec["qd"], rec["qdd"], rec["tau"]
        qpos, qvel, ctrl, qfrc = d.qpos, d.qvel, d.ctrl, d.qfrc_applied
        for s in range(n_steps):
            lift, roll = qpos[1], qpos[2]
            cl, sl, cr, sr = math.cos(lift), math.sin(lift), math.cos(roll), math.sin(roll)
            # the counterbalance: cb @ (1, cl, sl, cr, sr, cl cr, cl sr, sl cr, sl sr)
            qfrc[1] = (a0 + a1 * cl + a2 * sl + a3 * cr + a4 * sr
                       + cl * (a5 * cr + a6 * sr) + sl * (a7 * cr + a8 * sr))
            qfrc[2] = (b0 + b1 * cl + b2 * sl + b3 * cr + b4 * sr
                       + cl * (b5 * cr + b6 * sr) + sl * (b7 * cr + b8 * sr))
            # MuJoCo clamps ctrl and the actuator force to the effort limits
            ctrl[:] = pre[s] - kp * qpos - kd * qvel
            rq[s] = qpos
            rqd[s] = qvel
            mujoco.mj_step(m, d)
            # qacc and actuator_force belong to the pre-step state
            rqdd[s] = d.qacc
            rtau[s] = d.actuator_force
        rows = np.arange(edge, n_steps - edge, STEPS_PER_SAMPLE)[:need]
        sl_out = slice(k, k + len(rows))
        for key in names:
            out[key][sl_out] = rec[key][rows]
        if meas is not None:
            measured = sensing.measure(rq, rtau, noise_rng)
            for key, v in zip(names, measured, strict=True):
                meas[key][sl_out] = v[rows]
        episode[sl_out] = ep
        k += len(rows)
        bar.update(len(rows))
        ep += 1
    bar.close()
    extra = {}
    if meas is not None:
        extra = {f"{key}_meas": meas[key] for key in names}
        extra["sensing"] = sensing.to_json()
    return Dataset(out["q"], out["qd"], out["qdd"], out["tau"], episode, **extra)


def collect_cached(
    arm: Pr2Arm,
    path: str | Path,
    n_samples: int,
    *,
    seed: int,
    sensing: SensingModel,
    episode_s: float = 10.0,
    progress: bool = False,
    desc: str = "collect",
) -> tuple[Dataset, float | None]:
    """:func:`collect`, or the first ``n_samples`` rows of the file a previous call saved.

    The file is reused when it holds at least ``n_samples`` rows measured with the
    same sensing model; otherwise the data are collected and saved to ``path``.
    The caller keeps ``path`` distinct per seed and episode length.

    Parameters
    ----------
    arm, n_samples, seed, sensing, episode_s, progress, desc
        As for :func:`collect`.
    path : path
        The ``.npz`` cache file.

    Returns
    -------
    dataset : Dataset
    seconds : float or None
        Collection time, s; ``None`` when the file was reused.
    """
    path = Path(path)
    if path.exists():
        try:
            cached = Dataset.load(path)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile):
            cached = None  # damaged (a save cut short before saves were atomic): collect anew
        if (cached is not None and len(cached) >= n_samples
                and cached.sensing == sensing.to_json()):
            return cached.head(n_samples), None
    t0 = time.perf_counter()
    ds = collect(arm, n_samples, seed=seed, sensing=sensing, episode_s=episode_s,
                 progress=progress, desc=desc)
    ds.save(path)
    return ds, time.perf_counter() - t0


__all__ = [
    "COLLECT_KD",
    "COLLECT_KP",
    "SAMPLE_HZ",
    "SIGNALS",
    "Dataset",
    "collect",
    "collect_cached",
    "random_motion",
]
