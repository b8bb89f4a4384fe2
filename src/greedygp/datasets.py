"""Loaders for the robot inverse-dynamics data sets used in the paper (DESIGN §6).

* :func:`load_sarcos` — the IAS files (Nguyen-Tuong et al.): ``Sarcos_data.mat``
  (real SARCOS master arm, 13,922 train / 5,569 test) and ``SL_Sarcos_data.mat``
  (SL-simulated SARCOS, 14,904 / 5,520), each with ``X_train`` [n, 21] (7 joint
  positions, 7 velocities, 7 accelerations), ``Y_train`` [n, 7] (joint torques),
  ``X_test``, ``Y_test``.
* :func:`load_barrett` — the IAS Barrett WAM files of the paper's Fig. 3(c):
  ``Real_Barrett_data.mat`` (real robot) and ``SL_Barrett_data.mat`` (SL-simulated),
  each 12,000 train / 3,000 test rows plus ``X_hyper`` [1200, 21], ``Y_hyper``
  [1200, 7], a subset for fitting the hyperparameters of methods that cannot afford
  all rows (the full GPR).
* :func:`load_gpml_sarcos` — the GPML-book layout (``sarcos_inv.mat`` /
  ``sarcos_inv_test.mat``: one matrix each, 21 input columns then 7 torques).
* :func:`load_csv`, :func:`load_npz` — generic tables.
* :func:`deduplicate_test` — removes test rows whose inputs also occur in the
  training set (about half of real SARCOS's test rows, 90% of SL SARCOS's).

The default directory is ``../shared/data/sarcos_lgp`` next to the repository
(``../shared/data/barrett_ias`` for the Barrett files); ``$GREEDYGP_DATA`` or the
``root`` argument overrides it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

__all__ = [
    "DATA_ENV",
    "Dataset",
    "DatasetNotFoundError",
    "data_root",
    "deduplicate_test",
    "duplicate_mask",
    "load_barrett",
    "load_csv",
    "load_gpml_sarcos",
    "load_npz",
    "load_sarcos",
    "nmse",
]

#: environment variable naming the data directory
DATA_ENV = "GREEDYGP_DATA"

_SARCOS_FILES = {"real": "Sarcos_data.mat", "sl": "SL_Sarcos_data.mat"}
_BARRETT_FILES = {"real": "Real_Barrett_data.mat", "sl": "SL_Barrett_data.mat"}
_WHERE = (
    "The IAS robot-learning data (Sarcos_data.mat, SL_Sarcos_data.mat; Barrett WAM: "
    "Real_Barrett_data.mat, SL_Barrett_data.mat) are the files of "
    "Nguyen-Tuong, Seeger & Peters, 'Model learning with local Gaussian process "
    "regression' (2009), distributed by the IAS group at TU Darmstadt; the GPML layout "
    "(sarcos_inv.mat, sarcos_inv_test.mat) is at https://gaussianprocess.org/gpml/data/. "
    f"Put them in one directory and pass root=... or set ${DATA_ENV}."
)


class DatasetNotFoundError(FileNotFoundError):
    """A data file is missing; the message says where to get it."""


@dataclass(frozen=True)
class Dataset:
    """A train/test split.

    Attributes
    ----------
    name : str
    X_train : ndarray of shape (n, d)
    Y_train : ndarray of shape (n, k)
    X_test : ndarray of shape (n_test, d)
    Y_test : ndarray of shape (n_test, k)
    source : str
        File(s) it was read from.
    X_hyper : ndarray of shape (s, d) or None
        Rows the data set provides for fitting hyperparameters (Barrett), else None.
    Y_hyper : ndarray of shape (s, k) or None
    """

    name: str
    X_train: np.ndarray
    Y_train: np.ndarray
    X_test: np.ndarray
    Y_test: np.ndarray
    source: str = ""
    X_hyper: np.ndarray | None = None
    Y_hyper: np.ndarray | None = None

    @property
    def n_outputs(self) -> int:
        return int(self.Y_train.shape[1])

    def deduplicated(self) -> Dataset:
        """The same split with test rows whose inputs occur in the training set removed."""
        X_test, Y_test = deduplicate_test(self.X_train, self.X_test, self.Y_test)
        return replace(self, name=self.name + "-dedup", X_test=X_test, Y_test=Y_test)

    def subsample_train(self, n: int, seed: int = 0) -> Dataset:
        """A random ``n``-row training subset (test set unchanged), for quick runs."""
        if n >= self.X_train.shape[0]:
            return self
        idx = np.sort(np.random.default_rng(seed).choice(self.X_train.shape[0], n, replace=False))
        return replace(self, X_train=self.X_train[idx], Y_train=self.Y_train[idx])


def data_root(root: str | os.PathLike | None = None, collection: str = "sarcos_lgp") -> Path:
    """The data directory: ``root``, else ``$GREEDYGP_DATA``, else
    ``../shared/data/<collection>`` relative to the repository root
    (``collection``: ``"sarcos_lgp"`` or ``"barrett_ias"``)."""
    if root is not None:
        return Path(root)
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]
    return repo.parent / "shared" / "data" / collection


def _require(path: Path) -> Path:
    if not path.is_file():
        raise DatasetNotFoundError(f"data file not found: {path}. {_WHERE}")
    return path


def _loadmat(path: Path) -> dict:
    from scipy.io import loadmat

    try:
        return loadmat(path)
    except NotImplementedError:  # MATLAB v7.3 (HDF5) files
        raise ValueError(
            f"{path} is a MATLAB v7.3 file; re-save it with -v7 or convert it to NPZ"
        ) from None


def _check_split(name: str, X: np.ndarray, Y: np.ndarray, Xt: np.ndarray, Yt: np.ndarray):
    X, Y, Xt, Yt = (np.asarray(a, dtype=np.float64) for a in (X, Y, Xt, Yt))
    Y = Y.reshape(Y.shape[0], -1)
    Yt = Yt.reshape(Yt.shape[0], -1)
    if X.ndim != 2 or Xt.ndim != 2 or X.shape[1] != Xt.shape[1]:
        raise ValueError(
            f"{name}: inputs must be 2-D with equal columns, got {X.shape}, {Xt.shape}"
        )
    if X.shape[0] != Y.shape[0] or Xt.shape[0] != Yt.shape[0] or Y.shape[1] != Yt.shape[1]:
        raise ValueError(
            f"{name}: inconsistent shapes X {X.shape}, Y {Y.shape}, X_test {Xt.shape}, "
            f"Y_test {Yt.shape}"
        )
    for arr, what in ((X, "X_train"), (Y, "Y_train"), (Xt, "X_test"), (Yt, "Y_test")):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: {what} contains NaN or infinite values")
    return X, Y, Xt, Yt


def load_sarcos(kind: str = "real", root: str | os.PathLike | None = None) -> Dataset:
    """Load the IAS SARCOS split.

    Parameters
    ----------
    kind : {"real", "sl"}
        ``"real"``: the real SARCOS master arm (13,922 / 5,569); ``"sl"``: the
        SL-simulated SARCOS arm (14,904 / 5,520).
    root : path or None
        Directory with the MAT files (default: :func:`data_root`).

    Returns
    -------
    Dataset
        ``X`` [n, 21] = 7 positions, 7 velocities, 7 accelerations; ``Y`` [n, 7] torques.

    Raises
    ------
    DatasetNotFoundError
        If the file is missing (the message says where to get it).
    """
    if kind not in _SARCOS_FILES:
        raise ValueError(f"kind must be one of {sorted(_SARCOS_FILES)}, got {kind!r}")
    path = _require(data_root(root) / _SARCOS_FILES[kind])
    d = _loadmat(path)
    missing = [k for k in ("X_train", "Y_train", "X_test", "Y_test") if k not in d]
    if missing:
        raise ValueError(f"{path}: missing variables {missing}")
    X, Y, Xt, Yt = _check_split(str(path), d["X_train"], d["Y_train"], d["X_test"], d["Y_test"])
    return Dataset(f"sarcos-{kind}", X, Y, Xt, Yt, str(path))


def load_barrett(kind: str = "real", root: str | os.PathLike | None = None) -> Dataset:
    """Load the IAS Barrett WAM split (the paper's Fig. 3(c)).

    Parameters
    ----------
    kind : {"real", "sl"}
        ``"real"``: ``Real_Barrett_data.mat`` (the real WAM); ``"sl"``:
        ``SL_Barrett_data.mat`` (the SL-simulated WAM).
    root : path or None
        Directory with the MAT files (default: :func:`data_root` with
        ``collection="barrett_ias"``).

    Returns
    -------
    Dataset
        ``X_train`` [12000, 21] (7 positions, 7 velocities, 7 accelerations),
        ``Y_train`` [12000, 7] torques, ``X_test`` [3000, 21], ``Y_test`` [3000, 7],
        and ``X_hyper`` [1200, 21], ``Y_hyper`` [1200, 7], the rows meant for fitting
        the hyperparameters of methods that cannot use all rows.

    Raises
    ------
    DatasetNotFoundError
        If the file is missing (the message says where to get it).
    ValueError
        If a variable is missing or the shapes disagree.
    """
    if kind not in _BARRETT_FILES:
        raise ValueError(f"kind must be one of {sorted(_BARRETT_FILES)}, got {kind!r}")
    path = _require(data_root(root, "barrett_ias") / _BARRETT_FILES[kind])
    d = _loadmat(path)
    names = ("X_train", "Y_train", "X_test", "Y_test", "X_hyper", "Y_hyper")
    missing = [k for k in names if k not in d]
    if missing:
        raise ValueError(f"{path}: missing variables {missing}")
    X, Y, Xt, Yt = _check_split(str(path), d["X_train"], d["Y_train"], d["X_test"], d["Y_test"])
    Xh, Yh, _, _ = _check_split(f"{path} (hyper)", d["X_hyper"], d["Y_hyper"], Xt, Yt)
    if Xh.shape[1] != X.shape[1]:
        raise ValueError(f"{path}: X_hyper has {Xh.shape[1]} columns, X_train {X.shape[1]}")
    return Dataset(f"barrett-{kind}", X, Y, Xt, Yt, str(path), X_hyper=Xh, Y_hyper=Yh)


def load_gpml_sarcos(root: str | os.PathLike | None = None, n_inputs: int = 21) -> Dataset:
    """Load the GPML SARCOS layout: ``sarcos_inv.mat`` and ``sarcos_inv_test.mat``.

    Each file holds one matrix (``sarcos_inv`` [44484, 28], ``sarcos_inv_test``
    [4449, 28]); the first 21 columns are inputs, the last 7 the torques.

    Parameters
    ----------
    root : path or None
    n_inputs : int
        Number of leading input columns.
    """
    base = data_root(root)
    out = []
    for stem in ("sarcos_inv", "sarcos_inv_test"):
        path = _require(base / f"{stem}.mat")
        d = _loadmat(path)
        arrays = [v for k, v in d.items() if not k.startswith("__")]
        A = d.get(stem, arrays[0] if len(arrays) == 1 else None)
        if A is None or A.ndim != 2 or A.shape[1] <= n_inputs:
            raise ValueError(f"{path}: expected one matrix with more than {n_inputs} columns")
        out.append(np.asarray(A, dtype=np.float64))
    tr, te = out
    X, Y, Xt, Yt = _check_split(
        "gpml-sarcos", tr[:, :n_inputs], tr[:, n_inputs:], te[:, :n_inputs], te[:, n_inputs:]
    )
    return Dataset("sarcos-gpml", X, Y, Xt, Yt, str(base))


def load_npz(path: str | os.PathLike) -> Dataset:
    """Load a split from an NPZ file with arrays ``X_train, Y_train, X_test, Y_test``."""
    p = _require(Path(path))
    with np.load(p, allow_pickle=False) as f:
        missing = [k for k in ("X_train", "Y_train", "X_test", "Y_test") if k not in f]
        if missing:
            raise ValueError(f"{p}: missing arrays {missing}")
        X, Y, Xt, Yt = _check_split(str(p), f["X_train"], f["Y_train"], f["X_test"], f["Y_test"])
    return Dataset(p.stem, X, Y, Xt, Yt, str(p))


def load_csv(
    train: str | os.PathLike,
    test: str | os.PathLike,
    n_targets: int = 1,
    delimiter: str = ",",
    skip_header: int | None = None,
) -> Dataset:
    """Load a split from two CSV files whose last ``n_targets`` columns are targets.

    Parameters
    ----------
    train, test : path
    n_targets : int
    delimiter : str
    skip_header : int or None
        Header lines to skip; ``None`` skips one line if the first one is not numeric.
    """
    arrays = []
    for path in (train, test):
        p = _require(Path(path))
        skip = skip_header
        if skip is None:
            first = p.open().readline()
            try:
                [float(v) for v in first.strip().split(delimiter) if v.strip()]
                skip = 0
            except ValueError:
                skip = 1
        A = np.loadtxt(p, delimiter=delimiter, skiprows=skip, ndmin=2, dtype=np.float64)
        if A.shape[1] <= n_targets:
            raise ValueError(f"{p}: {A.shape[1]} columns, need more than n_targets={n_targets}")
        arrays.append(A)
    tr, te = arrays
    X, Y, Xt, Yt = _check_split(
        str(train), tr[:, :-n_targets], tr[:, -n_targets:], te[:, :-n_targets], te[:, -n_targets:]
    )
    return Dataset(Path(train).stem, X, Y, Xt, Yt, f"{train}, {test}")


def duplicate_mask(X_train: np.ndarray, X_test: np.ndarray) -> np.ndarray:
    """``mask[i]`` is True when test row ``i`` equals (bit for bit) some training row.

    Parameters
    ----------
    X_train : ndarray of shape (n, d)
    X_test : ndarray of shape (n_test, d)

    Returns
    -------
    ndarray of bool, shape (n_test,)
    """
    X_train = np.ascontiguousarray(X_train, dtype=np.float64) + 0.0  # -0.0 -> 0.0
    X_test = np.ascontiguousarray(X_test, dtype=np.float64) + 0.0
    if X_train.shape[1] != X_test.shape[1]:
        raise ValueError(f"column mismatch: {X_train.shape} vs {X_test.shape}")
    seen = {row.tobytes() for row in X_train}
    return np.fromiter((row.tobytes() in seen for row in X_test), dtype=bool, count=len(X_test))


def deduplicate_test(
    X_train: np.ndarray, X_test: np.ndarray, Y_test: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Test rows whose inputs do not occur in the training set: ``(X_test', Y_test')``."""
    keep = ~duplicate_mask(X_train, X_test)
    return X_test[keep], Y_test[keep]


def nmse(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray | float:
    """Normalized MSE, ``mean((y - y_hat)^2) / var(y)`` per column (DESIGN §6)."""
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    err = np.mean((y_true - y_pred) ** 2, axis=0) / np.var(y_true, axis=0)
    return float(err) if np.ndim(err) == 0 else err
