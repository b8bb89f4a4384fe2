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
* :func:`load_csv`, :func:`load_npz` — generic tables; :func:`read_table` — one
  numeric table from CSV, NPY, NPZ or MAT (the reader behind them and the CLI).
* :func:`deduplicate_test` — removes test rows whose inputs also occur in the
  training set (about half of real SARCOS's test rows, 90% of SL SARCOS's).
* :func:`nmse` — the normalised mean squared error every benchmark reports.

Where the files are (:func:`data_root`): the ``root`` argument, else the folder
``$GREEDYGP_DATA`` names (in either, its ``<collection>`` subfolder,
``sarcos_lgp`` or ``barrett_ias``, where there is one), else, only when greedygp is
imported from a source checkout, ``../shared/data/<collection>`` beside the
checkout. :func:`load_sarcos` and :func:`load_barrett` refuse files that are not the
IAS layout (21 inputs, 7 torques).
"""

from __future__ import annotations

import csv
import os
import warnings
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
    "read_table",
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
    f"Put them in one directory and pass root=... or set ${DATA_ENV} to it (in a source "
    "checkout, ../shared/data/<collection> beside the checkout is the default)."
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
        """A random ``n``-row training subset (test set unchanged), for quick runs.

        Parameters
        ----------
        n : int
            Rows to keep, at least 1. With ``n`` at least the training rows there
            are, the data set itself is returned (a ``UserWarning`` says so when
            ``n`` is more).
        seed : int

        Returns
        -------
        Dataset
            ``X_train`` (n, d) and ``Y_train`` (n, k): the chosen rows in their
            original order.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"subsample_train: n must be a positive integer, got {n!r}")
        if n >= self.X_train.shape[0]:
            if n > self.X_train.shape[0]:
                warnings.warn(
                    f"subsample_train({n}): {self.name} has only {self.X_train.shape[0]} "
                    "training rows; all of them are used",
                    UserWarning,
                    stacklevel=2,
                )
            return self
        idx = np.sort(np.random.default_rng(seed).choice(self.X_train.shape[0], n, replace=False))
        return replace(self, X_train=self.X_train[idx], Y_train=self.Y_train[idx])


def _source_checkout() -> Path | None:
    """The repository root when greedygp is imported from a source checkout, else None.

    A checkout holds this file as ``<root>/src/greedygp/datasets.py`` beside
    ``<root>/pyproject.toml``; an installed wheel does not.
    """
    package = Path(__file__).resolve().parent
    root = package.parents[1]
    if package.parent.name == "src" and (root / "pyproject.toml").is_file():
        return root
    return None


def data_root(root: str | os.PathLike | None = None, collection: str = "sarcos_lgp") -> Path:
    """The folder holding the data files of ``collection``.

    Looked up in this order:

    1. ``root``, when given: the folder, or its ``<collection>`` subfolder where
       there is one (as for the variable);
    2. ``$GREEDYGP_DATA``: the folder it names, or its ``<collection>`` subfolder
       where there is one (so one variable serves both collections);
    3. only when greedygp is imported from a source checkout (a development
       install): ``../shared/data/<collection>`` beside the checkout.

    Parameters
    ----------
    root : path or None
    collection : {"sarcos_lgp", "barrett_ias"}
        The SARCOS or the Barrett WAM files.

    Returns
    -------
    Path
        The folder (whether the files are there is checked by the loaders).

    Raises
    ------
    DatasetNotFoundError
        No ``root``, no ``$GREEDYGP_DATA`` and not a source checkout (the message
        names the three ways to say where the data are), or ``root`` is a file.
    """
    if root is not None:
        base = Path(root)
        if base.is_file():  # it looked for <the file>/Sarcos_data.mat
            raise DatasetNotFoundError(
                f"root={str(root)!r} is a file; pass the folder that holds the data files"
            )
        # root=../shared/data found nothing while $GREEDYGP_DATA=../shared/data did
        return base / collection if (base / collection).is_dir() else base
    env = os.environ.get(DATA_ENV)
    if env:
        base = Path(env)
        return base / collection if (base / collection).is_dir() else base
    checkout = _source_checkout()
    if checkout is not None:
        return checkout.parent / "shared" / "data" / collection
    raise DatasetNotFoundError(
        f"no data folder for {collection!r}: pass root=..., set ${DATA_ENV}, or run from a "
        f"source checkout with the files in ../shared/data/{collection}. {_WHERE}"
    )


def _require(path: Path) -> Path:
    """``path``, an existing file of the IAS data (the message says where to get them)."""
    if not path.parent.is_dir():
        raise DatasetNotFoundError(f"data folder not found: {path.parent} does not exist. {_WHERE}")
    if not path.is_file():
        raise DatasetNotFoundError(f"data file not found: {path}. {_WHERE}")
    return path


def _require_file(path: Path) -> Path:
    """``path``, an existing file of the caller's (a folder or a missing file is named)."""
    if path.is_dir():
        raise DatasetNotFoundError(f"{path}: is a folder, not a data file")
    if path.exists() and not path.is_file():  # e.g. <(command) in a shell
        raise DatasetNotFoundError(
            f"{path}: not a regular file (a pipe or a device); tables are read from files, "
            "so write the data to a file first"
        )
    if not path.is_file():
        raise DatasetNotFoundError(f"{path}: no such file")
    return path


def _loadmat(path: Path) -> dict:
    from scipy.io import loadmat

    try:
        return loadmat(path)
    except NotImplementedError:  # MATLAB v7.3 (HDF5) files
        raise ValueError(
            f"{path} is a MATLAB v7.3 file; re-save it with -v7 or convert it to NPZ"
        ) from None
    except Exception as exc:  # noqa: BLE001 - a damaged file raises IndexError, OSError, ...
        raise ValueError(f"{path}: cannot read MAT file ({type(exc).__name__}: {exc})") from None


def _check_split(name: str, X: np.ndarray, Y: np.ndarray, Xt: np.ndarray, Yt: np.ndarray):
    arrays = []
    for array, what in ((X, "X_train"), (Y, "Y_train"), (Xt, "X_test"), (Yt, "Y_test")):
        array = np.asarray(array)
        if array.dtype.kind not in "biuf":
            raise ValueError(f"{name}: {what} is not real numbers (dtype {array.dtype})")
        if array.ndim == 0 or array.shape[0] == 0:
            raise ValueError(f"{name}: {what} has no rows (shape {array.shape})")
        if array.size == 0:
            raise ValueError(f"{name}: {what} has no columns (shape {array.shape})")
        arrays.append(array.astype(np.float64))
    X, Y, Xt, Yt = arrays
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


#: the IAS files' layout (DESIGN §6): 7 positions, 7 velocities, 7 accelerations -> 7 torques
_IAS_INPUTS, _IAS_OUTPUTS = 21, 7


def _check_ias_layout(path: Path, X: np.ndarray, Y: np.ndarray) -> None:
    """A ``ValueError`` unless ``X`` has the IAS files' 21 columns and ``Y`` their 7."""
    if X.shape[1] != _IAS_INPUTS or Y.shape[1] != _IAS_OUTPUTS:
        raise ValueError(
            f"{path}: X_train has {X.shape[1]} columns and Y_train {Y.shape[1]}; the IAS files "
            f"have {_IAS_INPUTS} (7 joint positions, 7 velocities, 7 accelerations) and "
            f"{_IAS_OUTPUTS} (joint torques). For another layout use load_npz or load_csv"
        )


def load_sarcos(kind: str = "real", root: str | os.PathLike | None = None) -> Dataset:
    """Load the IAS SARCOS split.

    Parameters
    ----------
    kind : {"real", "sl"}
        ``"real"``: the real SARCOS master arm (13,922 / 5,569); ``"sl"``: the
        SL-simulated SARCOS arm (14,904 / 5,520).
    root : path or None
        Directory with the MAT files, or one with a ``sarcos_lgp`` subfolder that
        holds them (default: :func:`data_root`).

    Returns
    -------
    Dataset
        ``X`` [n, 21] = 7 positions, 7 velocities, 7 accelerations; ``Y`` [n, 7] torques.

    Raises
    ------
    DatasetNotFoundError
        If the file is missing (the message says where to get it).
    ValueError
        If the file is damaged, a variable is missing, the shapes disagree, a value
        is NaN or infinite, or the columns are not the IAS layout (21 inputs, 7
        torques).
    """
    if kind not in _SARCOS_FILES:
        raise ValueError(f"kind must be one of {sorted(_SARCOS_FILES)}, got {kind!r}")
    path = _require(data_root(root) / _SARCOS_FILES[kind])
    d = _loadmat(path)
    missing = [k for k in ("X_train", "Y_train", "X_test", "Y_test") if k not in d]
    if missing:
        raise ValueError(f"{path}: missing variables {missing}")
    X, Y, Xt, Yt = _check_split(str(path), d["X_train"], d["Y_train"], d["X_test"], d["Y_test"])
    _check_ias_layout(path, X, Y)
    return Dataset(f"sarcos-{kind}", X, Y, Xt, Yt, str(path))


def load_barrett(kind: str = "real", root: str | os.PathLike | None = None) -> Dataset:
    """Load the IAS Barrett WAM split (the paper's Fig. 3(c)).

    Parameters
    ----------
    kind : {"real", "sl"}
        ``"real"``: ``Real_Barrett_data.mat`` (the real WAM); ``"sl"``:
        ``SL_Barrett_data.mat`` (the SL-simulated WAM).
    root : path or None
        Directory with the MAT files, or one with a ``barrett_ias`` subfolder that
        holds them (default: :func:`data_root` with ``collection="barrett_ias"``).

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
        If the file is damaged, a variable is missing, the shapes disagree, a value
        is NaN or infinite, or the columns are not the IAS layout (21 inputs, 7
        torques).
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
    _check_ias_layout(path, X, Y)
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
        Directory with the two files, or one with a ``sarcos_lgp`` subfolder that
        holds them (default: :func:`data_root`).
    n_inputs : int
        Number of leading input columns (at least 1; the rest are targets).

    Raises
    ------
    DatasetNotFoundError
        If a file is missing.
    ValueError
        If ``n_inputs`` is not a positive integer, or a file is not one matrix with
        more than ``n_inputs`` columns.
    """
    if isinstance(n_inputs, bool) or not isinstance(n_inputs, (int, np.integer)) or (
        n_inputs < 1
    ):
        # a negative one cut the columns from the end (-7: 21 inputs and 7 targets of a
        # 28-column file, but the other way round for any other width)
        raise ValueError(f"load_gpml_sarcos: n_inputs must be a positive integer, got {n_inputs!r}")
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
    """Load a split from an NPZ file with arrays ``X_train, Y_train, X_test, Y_test``.

    Raises
    ------
    DatasetNotFoundError
        ``path`` is missing or a folder.
    ValueError
        The file is not a readable NPZ of real-number arrays, an array is missing or
        empty, or the shapes disagree; the message names the file.
    """
    p = _require_file(Path(path))
    f = _read_arrays(p)
    missing = [k for k in ("X_train", "Y_train", "X_test", "Y_test") if k not in f]
    if missing:
        raise ValueError(f"{p}: missing arrays {missing}")
    X, Y, Xt, Yt = _check_split(str(p), f["X_train"], f["Y_train"], f["X_test"], f["Y_test"])
    return Dataset(p.stem, X, Y, Xt, Yt, str(p))


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an NPZ or MAT file by name (MAT's ``__header__`` entries dropped)."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                return {k: archive[k] for k in archive.files}
        return {k: v for k, v in _loadmat(path).items() if not k.startswith("__")}
    except ValueError as exc:
        if str(exc).startswith(str(path)):  # _loadmat's own message
            raise
        raise ValueError(f"{path}: cannot read {suffix[1:].upper()} file ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - zip and MAT parsers raise many types
        raise ValueError(f"{path}: cannot read {suffix[1:].upper()} file ({exc})") from None


def _array_table(path: Path, key: str | None) -> np.ndarray:
    """Array ``key`` (or the only 1-D/2-D one) of an NPZ or MAT file as a (n, k) table."""
    arrays = _read_arrays(path)
    if key is None:
        tables = [k for k, v in arrays.items() if np.ndim(v) in (1, 2)]
        if len(tables) != 1:
            raise ValueError(
                f"{path}: holds arrays {sorted(arrays)}; choose one with key= (on the command "
                "line: --x-key, and --y-key for the targets of fit)"
            )
        key = tables[0]
    if key not in arrays:
        raise ValueError(f"{path}: no array {key!r}; it holds {sorted(arrays)}")
    return _as_table(path, f"array {key!r}", arrays[key])


def _as_table(path: Path, what: str, array: np.ndarray) -> np.ndarray:
    """A 1-D or 2-D array of real numbers as a float64 (n, k) table, else a ``ValueError``.

    Parameters
    ----------
    path : Path
        The file, for messages.
    what : str
        The array within it, for messages (``"array 'X'"``, ``"the array"``).
    array : ndarray of shape (n,) or (n, k)
    """
    table = np.asarray(array)
    if not np.issubdtype(table.dtype, np.number) or np.iscomplexobj(table):
        raise ValueError(f"{path}: {what} is not real numbers (dtype {table.dtype})")
    if table.ndim not in (1, 2):
        raise ValueError(f"{path}: {what} has shape {table.shape}; a table must be 1-D or 2-D")
    if table.shape[0] == 0 or table.size == 0:
        raise ValueError(f"{path}: {what} has no data rows")
    return table.reshape(table.shape[0], -1).astype(np.float64)


def _npy_table(path: Path) -> np.ndarray:
    """The one array of an NPY file (``np.save``) as a float64 (n, k) table."""
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - a damaged header raises ValueError, EOFError, ...
        raise ValueError(f"{path}: cannot read NPY file ({exc})") from None
    if not isinstance(array, np.ndarray):  # an NPZ archive under an .npy name
        array.close()
        raise ValueError(f"{path}: is an NPZ archive, not an NPY file; name it .npz")
    return _as_table(path, "the array", array)


def _header_cells(line: str, delimiter: str | None) -> list[str]:
    """The cells of one text line, quotes removed as a CSV writer puts them."""
    if delimiter is not None and len(delimiter) == 1:
        return [c.strip() for c in next(csv.reader([line.strip()], delimiter=delimiter), [])]
    return [c.strip() for c in line.strip().split(delimiter)]  # None: any whitespace


def _is_numeric(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells if c]
    except ValueError:
        return False
    return True


def _not_text(path: Path, exc: UnicodeDecodeError) -> str:
    """The message for a file that is not UTF-8 text (a binary file given as a table)."""
    byte = exc.object[exc.start : exc.start + 1].hex()
    return (
        f"{path}: not a text table (byte 0x{byte} at offset {exc.start} is not UTF-8); tables "
        "are read from UTF-8 text (.csv, .txt), .npy, .npz or .mat files"
    )


def _first_bad_line(path: Path, delimiter: str | None, skip: int) -> str | None:
    """Where a text table stops being numeric: its first line (counting from 1) that has a
    cell that is not a number or another number of cells than the first data line.

    Read the way ``np.loadtxt`` reads (``#`` starts a comment, blank lines are
    skipped), after the ``skip`` header lines; ``None`` when no such line is found
    (the caller then gives numpy's own message).
    """
    width = first = None
    try:
        with path.open(encoding="utf-8-sig") as handle:
            for number, line in enumerate(handle, start=1):
                body = line.split("#", 1)[0].strip()
                if number <= skip or not body:
                    continue
                cells = [c.strip() for c in body.split(delimiter)]
                for column, cell in enumerate(cells):
                    try:
                        float(cell)
                    except ValueError:
                        what = "an empty cell" if not cell else f"{cell!r} is not a number"
                        return (
                            f"line {number}, column {column} (counting lines from 1, columns "
                            f"from 0): {what}{_separator_hint(cell, delimiter)}"
                        )
                if width is None:
                    width, first = len(cells), number
                elif len(cells) != width:
                    return (
                        f"line {number} (counting from 1) has {len(cells)} columns, but line "
                        f"{first}, the first data line, has {width}"
                    )
    except (OSError, UnicodeDecodeError):
        return None
    return None


def _separator_hint(cell: str, delimiter: str | None) -> str:
    """``"; ... separated by ';'"`` when ``cell`` is numbers joined by another separator."""
    for separator, name in ((";", "';'"), ("\t", "tabs"), ("|", "'|'"), (None, "spaces")):
        parts = cell.split(separator)
        if separator == delimiter or len(parts) < 2:
            continue
        try:
            [float(part) for part in parts]
        except ValueError:
            continue
        return (
            f"; the columns seem to be separated by {name}, but they are read as separated "
            f"by {delimiter!r}"
        )
    return ""


def _csv_table(
    path: Path, delimiter: str, skip_header: int | None
) -> tuple[np.ndarray, list[str] | None]:
    """A delimited text table and its header's column names (None without a header).

    A byte-order mark is ignored, and so are lines that start with ``#`` (comments,
    as ``np.loadtxt`` reads them). With ``skip_header=None`` the first line that is
    neither blank nor a comment is a header if it is not numeric; its names (CSV
    quotes removed) must then match the width of the table.
    """
    leading: list[str] = []  # the lines up to and including the first row
    try:
        with path.open(encoding="utf-8-sig") as handle:
            for line in handle:
                leading.append(line)
                if skip_header is not None or (line.strip() and not line.lstrip().startswith("#")):
                    break
    except UnicodeDecodeError as exc:
        raise ValueError(_not_text(path, exc)) from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read as text ({exc})") from None
    first = _header_cells(leading[-1], delimiter) if leading else []
    if skip_header is not None:
        names, skip = (first if skip_header == 1 else None), skip_header
    elif leading and not leading[-1].lstrip().startswith("#") and not _is_numeric(first):
        names, skip = first, len(leading)
    else:
        names, skip = None, 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(path, delimiter=delimiter, skiprows=skip, ndmin=2,
                               dtype=np.float64, encoding="utf-8-sig")
    except UnicodeDecodeError as exc:  # further down than the lines read above
        raise ValueError(_not_text(path, exc)) from None
    except ValueError as exc:
        # numpy counts rows after the skipped lines and columns from 1, and suggests
        # its own arguments: name the file's line instead where it can be found
        where = _first_bad_line(path, delimiter, skip)
        raise ValueError(f"{path}: not a numeric CSV table ({where or exc})") from None
    if table.size == 0:
        raise ValueError(f"{path}: no data rows")
    if names is not None and len(names) != table.shape[1]:
        if skip_header is not None:
            names = None  # the lines skipped were not a header of this table
        else:
            raise ValueError(
                f"{path}: the header row has {len(names)} names but the rows have "
                f"{table.shape[1]} columns"
            )
    return table, names


def read_table(
    path: str | os.PathLike,
    key: str | None = None,
    *,
    delimiter: str = ",",
    skip_header: int | None = None,
) -> tuple[np.ndarray, list[str] | None]:
    """Read one numeric table from CSV, NPY, NPZ or MAT.

    Parameters
    ----------
    path : path
        ``.npy`` (one array, ``np.save``), ``.npz`` or ``.mat`` (MATLAB up to v7;
        v7.3 files are refused with a hint), anything else is read as delimited
        UTF-8 text with an optional header row of column names.
    key : str or None
        NPZ/MAT: the array to read (``None``: the only 1-D or 2-D array there is).
        Must be ``None`` for an NPY or a text file.
    delimiter : str
        Text files: the column separator.
    skip_header : int or None
        Text files: header lines to skip; ``None`` skips one line if the first one
        is not numeric (its cells are then the column names).

    Returns
    -------
    table : ndarray of shape (n, k), float64
    names : list of str or None
        The column names of a text file's header row.

    Raises
    ------
    DatasetNotFoundError
        ``path`` is not a file.
    ValueError
        The file is not a numeric table, or ``key`` is given for an NPY or a text
        file; the message names the file and why (for text: the first line that is
        not numbers, or whose number of cells differs from the first data line's).
    """
    path = _require_file(Path(path))
    if path.suffix.lower() in (".npz", ".mat"):
        return _array_table(path, key), None
    kind = "an NPY file holds one array" if path.suffix.lower() == ".npy" else (
        "a text table holds no named arrays")
    if key is not None:
        # ignoring it read the whole table: inputs and targets alike
        raise ValueError(f"{path}: {kind} (key {key!r} is for .npz and .mat files)")
    if path.suffix.lower() == ".npy":
        return _npy_table(path), None
    return _csv_table(path, delimiter, skip_header)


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

    Raises
    ------
    DatasetNotFoundError
        A file is missing or a folder.
    ValueError
        ``n_targets`` is not a positive integer, a file is not a numeric table with
        more than ``n_targets`` columns, or it holds NaN or infinity.
    """
    if isinstance(n_targets, bool) or not isinstance(n_targets, (int, np.integer)) or (
        n_targets < 1
    ):
        raise ValueError(f"load_csv: n_targets must be a positive integer, got {n_targets!r}")
    arrays = []
    for path in (train, test):
        p = _require_file(Path(path))
        A, _ = _csv_table(p, delimiter, skip_header)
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
    """Normalised mean squared error per column, ``mean((y - y_hat)^2) / var(y)`` (DESIGN §6).

    Parameters
    ----------
    y_true, y_pred : ndarray of shape (n,) or (n, k)
        Same shape.

    Returns
    -------
    float (1-D inputs) or ndarray of shape (k,)

    Raises
    ------
    ValueError
        The shapes differ, there are no rows, a value is NaN or infinite (a NaN
        prediction would otherwise give a NaN score), or a column of ``y_true`` is
        constant (its NMSE is undefined).
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"nmse: shape mismatch, y_true {y_true.shape} vs y_pred {y_pred.shape}")
    if y_true.ndim not in (1, 2) or y_true.shape[0] == 0:
        raise ValueError(f"nmse: expected (n,) or (n, k) with n > 0, got {y_true.shape}")
    for values, what in ((y_true, "y_true"), (y_pred, "y_pred")):
        bad = ~np.isfinite(values)
        if bad.any():
            raise ValueError(
                f"nmse: {what} has {int(bad.sum())} NaN or infinite value(s), the first in "
                f"row {int(np.argwhere(bad)[0][0])}"
            )
    var = np.var(y_true, axis=0)
    if np.any(var == 0):
        raise ValueError("nmse: y_true has a constant column; its NMSE is undefined")
    err = np.mean((y_true - y_pred) ** 2, axis=0) / var
    return float(err) if np.ndim(err) == 0 else err
