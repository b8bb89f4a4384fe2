"""What a real PR2 measures: the sensing model of the data collection.

The simulator knows the exact joint state and torque; a PR2 does not. This
module turns the simulator's 1 kHz truth into the signals a PR2 logs:

* **positions**: motor-side incremental encoders, read at the 1 kHz control
  rate of the PR2's EtherCAT loop, give the joint angle quantised to
  ``2 pi / (counts_per_motor_rev * |reduction|)`` rad;
* **velocities**: finite differences of the quantised positions, low-pass
  filtered (Butterworth, :attr:`SensingModel.velocity_cutoff_hz`);
* **accelerations**: not measured by the PR2 at all; a second difference of
  the quantised positions, low-pass filtered
  (:attr:`SensingModel.acceleration_cutoff_hz`);
* **torques**: the PR2 reports the commanded effort (motor current times the
  torque constant and the reduction), not a torque measurement: the logged
  torque is the effort the simulator applied plus actuator noise and a small
  bias per joint.

Data collection is offline, so the training data are differentiated with a
zero-phase filter (forward-backward, :func:`scipy.signal.sosfiltfilt`) and
central differences: no delay. A controller cannot look ahead; its causal
filter (:func:`scipy.signal.sosfilt` after backward differences) delays the
signal by the filter's group delay, :meth:`SensingModel.causal_delay_s`.
Online, the learned feed-forward is not fed measured signals at all: it is
evaluated on the *desired* trajectory ``(q_d, qd_d, qdd_d)``, as in the paper.

Every parameter with its value and where it comes from:

============================  =====================  ==============================
parameter                     value                  source
============================  =====================  ==============================
``reduction``                 63.16, 61.89, 32.65,   URDF ``mechanicalReduction`` of
                              36.17, 90.51, 60.17,   each arm transmission (the
                              60.17                  wrist is a differential; the
                                                     motor reduction is used)
``counts_per_motor_rev``      4800                   assumption: 1200-line optical
                                                     encoder, x4 quadrature
``sample_hz``                 1000                   PR2 control loop (EtherCAT)
``velocity_cutoff_hz``        30, 2nd order          assumption (a typical velocity
                                                     filter; the PR2 leaves the
                                                     filter to the controller)
``acceleration_cutoff_hz``    10, 2nd order          assumption (motions here are
                                                     below 2 Hz)
``torque_noise_std``          0.3 % of the effort    assumption (current sensing
                              limit: 0.09 Nm, wrist  of the motor boards)
                              0.03 Nm
``torque_bias``               +-0.1 % of the effort  assumption (current-sensor
                              limit: 0.03 Nm, wrist  offset)
                              0.01 Nm
============================  =====================  ==============================
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import signal

from .arm import SIM_DT

#: URDF ``mechanicalReduction`` of the right-arm transmissions (absolute values).
PR2_REDUCTION = np.array(
    [63.1552452977, 61.8948225713, 32.6525111499, 36.167452007, 90.5142857143,
     60.1714285714, 60.1714285714]
)
#: URDF effort limits of the arm joints, Nm (the scale of the torque errors).
_EFFORT = np.array([30.0, 30.0, 30.0, 30.0, 30.0, 10.0, 10.0])


def _default_noise() -> np.ndarray:
    return 0.003 * _EFFORT


def _default_bias() -> np.ndarray:
    return 0.001 * _EFFORT * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])


@dataclass(eq=False)
class SensingModel:
    """Parameters of the simulated PR2 sensors (see the module docstring for sources).

    Attributes
    ----------
    reduction : ndarray, shape (7,)
        Motor-to-joint gear reduction per joint.
    counts_per_motor_rev : float
        Encoder counts per motor revolution (after quadrature).
    sample_hz : float
        Rate at which positions are read, Hz; must equal the 1 kHz physics rate.
    velocity_cutoff_hz, acceleration_cutoff_hz : float
        Butterworth cutoff frequencies of the velocity and acceleration filters.
    filter_order : int
        Order of both Butterworth filters.
    torque_noise_std : ndarray, shape (7,)
        Standard deviation of the white actuator noise on the logged torque, Nm.
    torque_bias : ndarray, shape (7,)
        Constant offset of the logged torque, Nm.
    seed : int
        Seed of the torque noise.
    """

    reduction: np.ndarray = field(default_factory=PR2_REDUCTION.copy)
    counts_per_motor_rev: float = 4800.0
    sample_hz: float = 1000.0
    velocity_cutoff_hz: float = 30.0
    acceleration_cutoff_hz: float = 10.0
    filter_order: int = 2
    torque_noise_std: np.ndarray = field(default_factory=_default_noise)
    torque_bias: np.ndarray = field(default_factory=_default_bias)
    seed: int = 0

    def __post_init__(self) -> None:
        self.reduction = np.abs(np.asarray(self.reduction, dtype=np.float64))
        self.torque_noise_std = np.asarray(self.torque_noise_std, dtype=np.float64)
        self.torque_bias = np.asarray(self.torque_bias, dtype=np.float64)
        for name in ("reduction", "torque_noise_std", "torque_bias"):
            if getattr(self, name).shape != (7,):
                raise ValueError(f"{name} must have shape (7,), got {getattr(self, name).shape}")
        # NaN or inf passed every comparison below and made the measured signals NaN
        for name in ("reduction", "torque_noise_std", "torque_bias", "counts_per_motor_rev",
                     "sample_hz"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        if np.any(self.reduction <= 0) or self.counts_per_motor_rev <= 0:
            raise ValueError("reduction and counts_per_motor_rev must be positive")
        if np.any(self.torque_noise_std < 0):
            raise ValueError("torque_noise_std must be non-negative")
        if abs(self.sample_hz * SIM_DT - 1.0) > 1e-9:
            raise ValueError(f"sample_hz must be the physics rate {1 / SIM_DT:g} Hz")
        nyquist = self.sample_hz / 2
        for name in ("velocity_cutoff_hz", "acceleration_cutoff_hz"):
            if not 0 < getattr(self, name) < nyquist:
                raise ValueError(f"{name} must be in (0, {nyquist:g}) Hz")
        # the filters use the order as an integer; a fraction (2.7 ran as 2 but was
        # recorded as 2.7 in the data files) or a bool is refused
        if (isinstance(self.filter_order, bool)
                or not isinstance(self.filter_order, (int, np.integer))
                or self.filter_order < 1):
            raise ValueError(f"filter_order must be a positive integer, got {self.filter_order!r}")
        if (isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer))
                or self.seed < 0):
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SensingModel):
            return NotImplemented
        return self.to_json() == other.to_json()

    __hash__ = None  # mutable, compared by value

    # ------------------------------------------------------------ parameters
    @property
    def resolution(self) -> np.ndarray:
        """Joint-angle quantisation step per joint, rad, shape (7,)."""
        return 2.0 * np.pi / (self.counts_per_motor_rev * self.reduction)

    @property
    def dt(self) -> float:
        """Sampling interval, s."""
        return 1.0 / self.sample_hz

    def _sos(self, cutoff_hz: float) -> np.ndarray:
        return signal.butter(int(self.filter_order), cutoff_hz, fs=self.sample_hz, output="sos")

    def causal_delay_s(self, cutoff_hz: float) -> float:
        """Low-frequency group delay of the causal Butterworth filter, s.

        Evaluated numerically at 1 % of the cutoff (for order 2 it is
        ``sqrt(2) / (2 pi f_c)``).
        """
        b, a = signal.sos2tf(self._sos(cutoff_hz))
        _, gd = signal.group_delay((b, a), w=[0.01 * cutoff_hz], fs=self.sample_hz)
        return float(gd[0]) * self.dt

    def to_json(self) -> str:
        """The parameters as a JSON string (stored in the data files)."""
        return json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v)
                           for k, v in asdict(self).items()}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SensingModel:
        """Inverse of :meth:`to_json`."""
        return cls(**json.loads(text))

    # ------------------------------------------------------------ signals
    def quantize(self, q: np.ndarray) -> np.ndarray:
        """Encoder reading: ``q`` rounded to the joint resolution.

        Parameters
        ----------
        q : ndarray, shape (n, 7)
            True joint angles, rad.

        Returns
        -------
        ndarray, shape (n, 7)
        """
        res = self.resolution
        return np.round(np.asarray(q, dtype=np.float64) / res) * res

    def differentiate(
        self, q_measured: np.ndarray, *, zero_phase: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Velocity and acceleration estimates from positions sampled at ``sample_hz``.

        Parameters
        ----------
        q_measured : ndarray, shape (n, 7)
            Quantised positions of one continuous recording, n >= 16.
        zero_phase : bool
            ``True`` (offline): central differences and forward-backward
            filtering, no delay. ``False`` (what a controller can do online):
            backward differences and a causal filter, delayed by
            :meth:`causal_delay_s` plus half a sample per difference.

        Returns
        -------
        qd, qdd : ndarray, shape (n, 7)
            rad/s and rad/s^2.
        """
        q = np.asarray(q_measured, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"positions must be (n, 7), got {q.shape}")
        if q.shape[0] < 16:
            raise ValueError(f"need at least 16 samples to differentiate, got {q.shape[0]}")
        dt = self.dt
        sos_v = self._sos(self.velocity_cutoff_hz)
        sos_a = self._sos(self.acceleration_cutoff_hz)
        if zero_phase:
            qd_raw = np.gradient(q, dt, axis=0)
            qdd_raw = np.empty_like(q)
            qdd_raw[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / dt**2
            qdd_raw[0], qdd_raw[-1] = qdd_raw[1], qdd_raw[-2]
            return (signal.sosfiltfilt(sos_v, qd_raw, axis=0),
                    signal.sosfiltfilt(sos_a, qdd_raw, axis=0))
        qd_raw = np.empty_like(q)
        qd_raw[1:] = np.diff(q, axis=0) / dt
        qd_raw[0] = qd_raw[1]
        qdd_raw = np.empty_like(q)
        qdd_raw[2:] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / dt**2
        qdd_raw[:2] = qdd_raw[2]
        # start the filters in their steady state for the first sample
        zi_v = signal.sosfilt_zi(sos_v)[:, :, None] * qd_raw[0][None, None, :]
        zi_a = signal.sosfilt_zi(sos_a)[:, :, None] * qdd_raw[0][None, None, :]
        return (signal.sosfilt(sos_v, qd_raw, axis=0, zi=zi_v)[0],
                signal.sosfilt(sos_a, qdd_raw, axis=0, zi=zi_a)[0])

    def measure_torque(self, tau_applied: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Logged effort: the applied torque plus bias and white actuator noise.

        Parameters
        ----------
        tau_applied : ndarray, shape (n, 7)
            Torque the simulator applied, Nm.
        rng : numpy Generator

        Returns
        -------
        ndarray, shape (n, 7)
        """
        tau = np.asarray(tau_applied, dtype=np.float64)
        return tau + self.torque_bias + self.torque_noise_std * rng.standard_normal(tau.shape)

    def measure(
        self, q_true: np.ndarray, tau_applied: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All logged signals of one recording at ``sample_hz`` (offline, zero phase).

        Parameters
        ----------
        q_true : ndarray, shape (n, 7)
            True joint angles at every physics step.
        tau_applied : ndarray, shape (n, 7)
            Applied torques at the same steps.
        rng : numpy Generator
            Source of the torque noise.

        Returns
        -------
        q, qd, qdd, tau : ndarray, shape (n, 7)
            Measured positions, velocity and acceleration estimates, logged effort.
        """
        q = self.quantize(q_true)
        qd, qdd = self.differentiate(q, zero_phase=True)
        return q, qd, qdd, self.measure_torque(tau_applied, rng)


__all__ = ["PR2_REDUCTION", "SensingModel"]
