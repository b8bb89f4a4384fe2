"""Checkpoints of long fits: evaluation logs on disk, so that a killed fit resumes bit for bit.

A fit's time goes into its NLL + gradient evaluations (the M-steps of
:func:`greedygp.em.fit_dtc`, FITC's joint optimisation), and the fits are
deterministic: a fit restarted from its beginning retraces the same path. An
estimator given ``checkpoint=directory`` therefore keeps, per output, an
append-only log of every evaluation (:class:`FileEvaluationLog`, the file-backed
:class:`greedygp._optimize.EvaluationLog`); a refit with the same directory
answers the logged evaluations from it, evaluates for real from the log's end
(or from the first evaluation whose argument differs) on, and ends with the
hyperparameters, active set and predictions of an uninterrupted fit, bitwise.
Selection and rebuilds are re-run.

This module is the only one that touches files for it, and only the estimator
layer creates its objects.

The directory holds:

``fit.json``
    The fingerprint of the fit: library version, a SHA-256 of the package's
    Python sources (a log written by other code is refused), estimator class, its
    parameters (all but ``checkpoint``, ``callback``, ``verbose``, ``n_jobs``,
    ``blas_threads`` and ``prior_mean``, which do not change the model's
    mathematics; the prior mean's effect is in the data digest), the SHA-256 of
    the standardised training inputs and targets, and the random seed. A refit
    whose fingerprint differs is refused with a :class:`CheckpointError` naming
    what changed. With ``random_state`` ``None`` or a generator, the seed drawn
    by the first fit is kept here and reused, so that the refit retraces it. The
    file is created whole and exclusively: of two fits started on a new directory
    at once, the one that comes second reads (and uses the seed of) the other's.
``output_<j>.log``
    Output ``j``'s evaluations. A header (magic ``GGPELOG1``, length, CRC-32,
    the fingerprint as JSON with ``output = j``) and then one record per
    evaluation, each ``b"GGPR"``, CRC-32 of the payload, payload length (u64)
    and the payload: evaluation index (u64), the 32-byte SHA-256 digest of the
    argument and its context, value (f64), flags (u32; 1 = the evaluation raised
    ``LinAlgError``), seconds it took (f64), the length of a JSON object of the
    state it changed (u32) and that object, then the gradient (f64 each). All
    little-endian. Every record is written with one ``write`` and then flushed
    and ``fsync``-ed. A compacted log (:func:`compact`) starts at a later
    evaluation: its header is ``GGPELOG2`` with that position (u64) after the
    CRC-32, which then covers the JSON and the position, and its first record has
    that index.
``output_<j>.state``
    FITC only: the last optimizer state of output ``j``'s L-BFGS-B run
    (:class:`greedygp._optimize.OptimizerState`), saved between iterations at most
    every :data:`STATE_INTERVAL` seconds and replaced atomically: a NumPy ``.npz``
    of L-BFGS-B's arrays (``(2 maxcor + 11) p`` float64 and ``3 p`` int32 for ``p``
    parameters, ``(16 maxcor + 100) p`` bytes: 7.7 MB for a FITC fit with pseudo-inputs
    at m = 1400, d = 21, 10.9 MB at m = 2000) and a JSON ``meta`` entry
    with the fingerprint, the run's key, SciPy's version (``scipy``; states saved
    before it was recorded lack it) and the log's position. A resumed fit
    goes on from that state instead of replaying the evaluations before it; so
    :func:`compact` can drop those from the log, which leaves the state, the
    records after it and ``fit.json`` (a few MB instead of hundreds) to move or
    keep. A compacted log then needs its state: when the state is missing or
    cannot be used (the run's key holds SciPy's version, so another SciPy's state
    is never used), the fit is refused with a :class:`CheckpointError` that says
    why, and the files are left as they were.

Crash safety: a record cut short by a kill (fewer bytes than its header announces,
or a tail of zero bytes, also one that starts inside the last record: a write whose
end did not reach the disk while the file's size did) is dropped when the log is
opened, and the file is truncated to the last whole record; a log of zero bytes only
(its header never reached the disk) is started again. A record whose checksum fails
otherwise, whose index is out of sequence, or whose length (or the header's) reaches
past a later record's marker, is corruption and raises a :class:`CheckpointError`
(never misread). A log is locked (``flock``) while a fit has it open: a second fit
on the same directory at the same time gets a :class:`CheckpointBusyError` instead
of writing into it (and has changed nothing: a log is opened without truncation and
read only once locked; the lock is taken again when :func:`compact` or :func:`rekey`
replaced the file meanwhile). A record whose digest differs from the argument being
evaluated means the fit took another path (different threads can round differently):
that record and all after it are dropped and the fit evaluates for real from there.
A state file that cannot be read, or whose fingerprint is another fit's, is refused
like a log.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from numbers import Integral
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: logs are not locked against a second process
    fcntl = None  # type: ignore[assignment]

from ._optimize import Evaluation, OptimizerState, count_seek
from ._version import __version__
from .model_file import fsync_directory, write_atomically

__all__ = [
    "CheckpointBusyError",
    "CheckpointError",
    "FileEvaluationLog",
    "FileOptimizerState",
    "FitCheckpoint",
    "STATE_INTERVAL",
    "compact",
    "rekey",
]

FORMAT_VERSION = 1
_HEADER_MAGIC = b"GGPELOG1"
_HEADER = struct.Struct("<8sQI")  # magic, JSON length, CRC-32 of the JSON
_BASED_MAGIC = b"GGPELOG2"
_BASE = struct.Struct("<Q")  # GGPELOG2: the first record's position, after the CRC-32
#: least seconds between two saves of an optimizer state (each ``(16 maxcor + 100) p`` bytes)
STATE_INTERVAL = 30.0
_RECORD_MAGIC = b"GGPR"
_RECORD = struct.Struct("<4sIQ")  # magic, CRC-32 of the payload, payload length
_PAYLOAD = struct.Struct("<Q32sdIdI")  # index, digest, value, flags, seconds, state length
_FAILED = 1

#: estimator parameters that do not change what a fit computes
UNFINGERPRINTED_PARAMS = frozenset(
    {"checkpoint", "callback", "verbose", "n_jobs", "blas_threads", "prior_mean"}
)


T = TypeVar("T")


class CheckpointError(ValueError):
    """A checkpoint written for another fit, or a corrupted one."""


class CheckpointBusyError(CheckpointError):
    """An evaluation log that another fit (another process) has open."""


class _OtherFitError(CheckpointError):
    """A log or state whose fingerprint is not the one asked for (:func:`rekey` tries both)."""


def _canonical(name: str, value: Any) -> Any:
    """A JSON-comparable form of the estimator parameter ``name``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, Integral):
        return int(value)
    if isinstance(value, float):
        return float.hex(value)
    if isinstance(value, (np.ndarray, list, tuple, np.floating)):
        array = np.asarray(value)
        if array.dtype.kind in "fc":
            return [float.hex(float(x)) for x in array.ravel()] + [list(array.shape)]
        return array.tolist()
    text = repr(value)
    if " at 0x" in text:  # an object's address: the next process could not recognise it
        raise CheckpointError(
            f"parameter {name}={text} has no representation that a resumed fit could "
            "compare; pass a plain value or fit without checkpoint"
        )
    return text


def _array_digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


class FitCheckpoint:
    """One fit's checkpoint directory: its fingerprint, seed and per-output logs.

    Parameters
    ----------
    directory : str or path-like
        Created if missing.
    estimator : object
        The estimator being fitted (its class name and ``get_params()`` go into
        the fingerprint).
    X : ndarray of shape (n, d)
        The standardised training inputs the fit sees.
    Y : ndarray of shape (n, k)
        The standardised training targets.
    random_state : int, RandomState, Generator or None
        The estimator's ``random_state``.
    draw_seed : callable
        ``random_state -> int``, the estimator's own seed draw, used when no seed is
        stored yet (or when ``random_state`` is an int, which fixes it).

    Attributes
    ----------
    seed : int
        The fit's seed (stored one reused unless ``random_state`` is an int).
    fingerprint : dict
        The content of ``fit.json``.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        estimator: Any,
        X: np.ndarray,
        Y: np.ndarray,
        random_state: Any,
        draw_seed: Callable[[Any], int],
    ) -> None:
        if not os.fspath(directory):
            # Path("") is the working directory: the logs would land there unasked
            raise CheckpointError("checkpoint '' names no directory; use None for no checkpoint")
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise CheckpointError(f"checkpoint {str(self.directory)!r} is not a directory")
        self.directory.mkdir(parents=True, exist_ok=True)
        params = {
            name: _canonical(name, value)
            for name, value in sorted(estimator.get_params(deep=False).items())
            if name not in UNFINGERPRINTED_PARAMS and name != "random_state"
        }
        fixed_seed = isinstance(random_state, Integral) and not isinstance(random_state, bool)
        fingerprint: dict[str, Any] = {
            "format": FORMAT_VERSION,
            "library": f"greedygp {__version__}",
            "code": _source_digest(),
            "estimator": type(estimator).__name__,
            "params": params,
            "random_state": int(random_state) if fixed_seed else "drawn",
            "data": {"X": _array_digest(X), "Y": _array_digest(Y)},
        }
        path = self.directory / "fit.json"
        stored = self._stored(path)
        seed: Any = None
        if stored is None:
            seed = int(draw_seed(random_state))
            text = json.dumps({**fingerprint, "seed": seed}, indent=1, sort_keys=True).encode()
            if not _create_exclusively(path, text):
                # another fit created it since: its seed is the one its logs are under
                stored = self._stored(path)
                if stored is None:
                    raise CheckpointError(
                        f"{path}: created and removed by another process; fit again"
                    )
        if stored is not None:
            seed = stored.get("seed")
            rest = {k: v for k, v in stored.items() if k != "seed"}
            if rest != fingerprint or not isinstance(seed, int):
                raise CheckpointError(
                    f"checkpoint {str(self.directory)!r} was written for another fit "
                    f"({_differences(rest, fingerprint)}); use another directory or remove "
                    "this one"
                )
        self.seed = int(seed)
        self.fingerprint = {**fingerprint, "seed": self.seed}

    def _stored(self, path: Path) -> dict[str, Any] | None:
        """The object in ``fit.json``, or ``None`` when there is none."""
        try:
            stored = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            what = str(exc)
        else:
            if isinstance(stored, dict):
                return stored
            what = f"a JSON {type(stored).__name__}, not an object"
        # the logs' headers hold the fingerprint and seed it recorded: a fit.json written
        # again (a seed drawn again, for random_state None) would not open them
        raise CheckpointError(
            f"{path}: unreadable ({what}); remove it together with the rest of the "
            f"checkpoint directory {str(self.directory)!r} to start afresh (its logs hold "
            "the fingerprint and seed it recorded)"
        )

    def log(self, output: int) -> FileEvaluationLog:
        """Output ``output``'s evaluation log (opened, replay cursor at its start)."""
        return FileEvaluationLog(
            self.directory / f"output_{int(output)}.log", {**self.fingerprint, "output": output}
        )

    def optimizer_state(self, output: int, log: FileEvaluationLog) -> FileOptimizerState:
        """Output ``output``'s optimizer state file, going with its open ``log``."""
        return FileOptimizerState(
            self.directory / f"output_{int(output)}.state",
            {**self.fingerprint, "output": output},
            log,
        )


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """SHA-256 of this package's Python sources (names and bytes).

    The version string does not change between commits, while any edit of the
    numerics can change the values a log holds; a log written by other code is
    therefore refused rather than replayed.
    """
    h = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        h.update(path.relative_to(package).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()


def _create_exclusively(path: Path, data: bytes) -> bool:
    """Create the file ``path`` holding ``data``, complete, unless it exists; whether it did.

    The bytes go to a temporary file that is flushed to disk and then linked to
    ``path``, which fails when ``path`` exists: of two fits that start on the same
    directory at once, one creates ``fit.json`` and the other reads it (its seed,
    for ``random_state=None``, is then the one both use). Where hard links are not
    available, ``path`` is created with ``O_EXCL`` and written.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{os.urandom(4).hex()}.tmp")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)

    def write_new(target: Path) -> None:  # raises FileExistsError if it exists
        with os.fdopen(os.open(target, flags, 0o666), "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())

    try:
        write_new(tmp)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError:  # no hard links here (some file systems)
            try:
                write_new(path)
            except FileExistsError:
                return False
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
    fsync_directory(path.parent)  # make the new name durable
    return True


def _scipy_version() -> str:
    """SciPy's version, which keys an optimizer state (:func:`greedygp._optimize._run_key`)."""
    import scipy

    return str(scipy.__version__)


def _header_bytes(text: bytes, base: int) -> bytes:
    """A log's header for the fingerprint JSON ``text`` (``GGPELOG2`` when ``base`` > 0)."""
    if base == 0:
        return _HEADER.pack(_HEADER_MAGIC, len(text), zlib.crc32(text)) + text
    based = _BASE.pack(int(base))
    return _HEADER.pack(_BASED_MAGIC, len(text), zlib.crc32(text + based)) + based + text


def _state_bytes(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """An ``output_<j>.state`` file: ``.npz`` of ``arrays`` and the JSON ``meta`` entry."""
    buffer = io.BytesIO()
    entries: dict[str, Any] = {
        "meta": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8),
        **arrays,
    }
    np.savez(buffer, **entries)
    return buffer.getvalue()


def _differences(stored: dict, current: dict) -> str:
    """Which fingerprint entries differ, for the error message."""
    keys = []
    for key in sorted(set(stored) | set(current)):
        if key == "params":
            a, b = stored.get(key) or {}, current.get(key) or {}
            keys += [f"parameter {p}" for p in sorted(set(a) | set(b)) if a.get(p) != b.get(p)]
        elif key == "data":
            a, b = stored.get(key) or {}, current.get(key) or {}
            keys += [f"training {p}" for p in sorted(set(a) | set(b)) if a.get(p) != b.get(p)]
        elif stored.get(key) != current.get(key):
            keys.append(f"{key} {stored.get(key)!r} != {current.get(key)!r}")
    return ", ".join(keys) or "an unknown field"


class FileEvaluationLog:
    """:class:`greedygp._optimize.EvaluationLog` in an append-only file (module docstring).

    Parameters
    ----------
    path : path-like
        Created with a header holding ``fingerprint`` if missing or empty.
    fingerprint : dict
        JSON-serialisable; an existing file with another fingerprint is refused.

    Attributes
    ----------
    base : int
        The position of the first record (0 unless compacted).
    cursor : int
        The replay cursor's position.
    replayed, evaluated, dropped, skipped : int
        Evaluations answered from the file, computed and appended, records
        dropped (a cut-short tail when opened, a digest mismatch, a seek outside
        the records), and positions jumped over by
        :meth:`seek` (evaluations a loaded optimizer state made unnecessary).
    replayed_seconds, skipped_seconds : float
        Seconds the replayed evaluations took when they were computed, and those
        the skipped ones took (as the state that skipped them recorded).
    elapsed : float
        Seconds of all evaluations before the cursor, when they were computed.
    """

    def __init__(self, path: str | os.PathLike, fingerprint: dict) -> None:
        self.path = Path(path)
        self.replayed = self.evaluated = self.dropped = self.skipped = 0
        self.replayed_seconds = self.skipped_seconds = self.elapsed = 0.0
        self._header_json = json.dumps(fingerprint, sort_keys=True).encode()
        self.base = 0
        self._file, self._opened_size = self._open_locked()
        try:
            start = self._read_header(self._header_json) if self._opened_size else None
            if start is None:  # new, a header cut short by a kill, or zeros only
                self._file.truncate(0)
                start = self._write_header(0)
            # (offset, digest) of every whole record, in order
            self._records: list[tuple[int, bytes]] = self._scan(start)
        except BaseException:
            self._file.close()
            raise
        self.cursor = 0

    # --- the EvaluationLog protocol -------------------------------------------------

    def next(self, digest: bytes) -> Evaluation | None:
        if self.cursor < self.base:
            # the records start later (compacted): only an optimizer state could stand for
            # the evaluations before them, and none was loaded; starting again at the
            # cursor would throw the records away
            raise self._compacted_error(
                f"the fit asks for evaluation {self.cursor} and no optimizer state was "
                "loaded to stand for the evaluations before the first record (a fit uses "
                "none when greedygp's L-BFGS-B driver does not match this SciPy, "
                f"{_scipy_version()}: a RuntimeWarning says so)",
                "install the SciPy the checkpoint was written with",
            )
        index = self.cursor - self.base
        if index >= len(self._records):
            return None
        offset, stored = self._records[index]
        if stored != digest:  # another path from here on: those records are stale
            self.dropped += len(self._records) - index
            del self._records[index:]
            self._file.seek(offset)
            self._file.truncate()
            self._sync()
            return None
        evaluation = self._read_record(offset, self.cursor)
        self.cursor += 1
        self.replayed += 1
        self.replayed_seconds += evaluation.seconds
        self.elapsed += evaluation.seconds
        return evaluation

    def append(self, digest: bytes, evaluation: Evaluation) -> None:
        if self.cursor != self.base + len(self._records):
            raise RuntimeError("append before the log's end: replay it first")
        state = json.dumps(evaluation.state, sort_keys=True).encode()
        gradient = np.ascontiguousarray(evaluation.gradient, dtype="<f8")
        payload = (
            _PAYLOAD.pack(
                self.cursor,
                bytes(digest),
                float(evaluation.value),
                _FAILED if evaluation.failed else 0,
                float(evaluation.seconds),
                len(state),
            )
            + state
            + gradient.tobytes()
        )
        self._file.seek(0, os.SEEK_END)
        offset = self._file.tell()
        self._write(_RECORD.pack(_RECORD_MAGIC, zlib.crc32(payload), len(payload)) + payload)
        self._records.append((offset, bytes(digest)))
        self.cursor += 1
        self.evaluated += 1
        self.elapsed += float(evaluation.seconds)

    def seek(self, position: int, elapsed: float | None = None) -> None:
        """Move the cursor to ``position`` (protocol); ``elapsed``: seconds before it."""
        position = int(position)
        if not count_seek(self, position, elapsed, len(self._records)):
            self._restart_at(position)
        self.cursor = position

    # --- file handling --------------------------------------------------------------

    def _open_locked(self) -> tuple[io.BufferedRandom, int]:
        """The file at ``path`` (created if missing, never truncated), locked; its size.

        The size is read after the lock: a file that another fit created and wrote
        meanwhile is not taken for a new one (and is left as it is when that fit
        holds the lock). A file that :func:`compact` or :func:`rekey` replaced (by a
        rename) between the open and the lock is not the one at ``path`` any more:
        the lock would guard a file no one reads, so it is opened again.
        """
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
            file = os.fdopen(fd, "r+b")
            try:
                if fcntl is not None:
                    try:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        raise CheckpointBusyError(
                            f"{self.path} is open in another fit; wait for it to finish or "
                            "use another checkpoint directory"
                        ) from None
                held = os.fstat(fd)
                try:
                    now = os.stat(self.path)
                except FileNotFoundError:  # removed meanwhile: create it again
                    now = None
            except BaseException:
                file.close()
                raise
            if now is not None and (now.st_ino, now.st_dev) == (held.st_ino, held.st_dev):
                return file, held.st_size
            file.close()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> FileEvaluationLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._records)

    def _restart_at(self, position: int) -> None:
        """Drop every record; the log goes on from ``position`` (a new header)."""
        self.dropped += len(self._records)
        self._records = []
        self._file.seek(0)
        self._file.truncate()
        self._write_header(position)

    def _write_header(self, base: int) -> int:
        """Write the header on an empty file; its size."""
        self.base = int(base)
        self._file.seek(0)
        self._write(_header_bytes(self._header_json, self.base))
        return self._file.tell()

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._sync()

    def _compacted_error(self, why: str, fix: str) -> CheckpointError:
        """The refusal of a compacted log that the fit cannot resume (files left as they are)."""
        return CheckpointError(
            f"{self.path}: the log was compacted at evaluation {self.base} (the records "
            f"before it were dropped by greedygp.checkpoint.compact), but {why}; {fix}, or "
            f"remove the checkpoint directory {str(self.path.parent)!r} to start the fit "
            "afresh (the checkpoint's files are left as they were)"
        )

    def _corrupt(self, what: str) -> CheckpointError:
        return CheckpointError(
            f"{self.path}: {what}; the evaluation log is corrupted: remove the checkpoint "
            f"directory {str(self.path.parent)!r} to start the fit afresh"
        )

    def _read_header(self, expected: bytes) -> int | None:
        """Offset of the first record (and ``base``), or ``None`` when cut short."""
        f = self._file
        f.seek(0)
        head = f.read(_HEADER.size)
        magics = (_HEADER_MAGIC, _BASED_MAGIC)
        if len(head) < _HEADER.size:
            if not any(m.startswith(head[: len(m)]) for m in magics):
                if self._last_nonzero() < 0:
                    return None  # only zeros: nothing of the header reached the disk
                raise CheckpointError(f"{self.path} is not a greedygp evaluation log")
            return None
        magic, length, crc = _HEADER.unpack(head)
        if magic not in magics:
            if self._last_nonzero() < 0:
                return None
            raise CheckpointError(f"{self.path} is not a greedygp evaluation log")
        extra = _BASE.size if magic == _BASED_MAGIC else 0
        size = f.seek(0, os.SEEK_END)
        if _HEADER.size + extra + length > size:
            # a header cut short by a kill has no records after it; a length field that
            # reaches past records is corrupted (rewriting the header would lose them)
            f.seek(_HEADER.size)
            if self._record_marker_in_rest():
                raise self._corrupt("the header's length field is wrong")
            return None
        f.seek(_HEADER.size)
        based = f.read(extra)
        text = f.read(length)
        if zlib.crc32(text + based) != crc:
            raise self._corrupt("the header's checksum fails")
        if text != expected:
            stored = json.loads(text)
            raise _OtherFitError(
                f"{self.path} was written for another fit "
                f"({_differences(stored, json.loads(expected))}); use another checkpoint "
                "directory or remove this one"
            )
        self.base = _BASE.unpack(based)[0] if extra else 0
        return _HEADER.size + extra + length

    def _scan(self, start: int) -> list[tuple[int, bytes]]:
        """Check every record from ``start``; drop (truncate) a tail cut short by a kill."""
        f = self._file
        size = f.seek(0, os.SEEK_END)
        records: list[tuple[int, bytes]] = []
        offset = start
        while offset < size:
            f.seek(offset)
            head = f.read(_RECORD.size)
            cut_short = len(head) < _RECORD.size
            if not cut_short:
                magic, crc, length = _RECORD.unpack(head)
                if magic != _RECORD_MAGIC:
                    if not self._zeros_from(offset):
                        raise self._corrupt(f"no record marker at byte {offset}")
                    cut_short = True
                elif offset + _RECORD.size + length > size:
                    # the last record, cut short by a kill; records after it mean that
                    # its length field is corrupted (truncating would lose them)
                    if self._record_marker_in_rest():
                        raise self._corrupt(
                            f"the length of record {self.base + len(records)} (byte "
                            f"{offset}) is wrong"
                        )
                    cut_short = True
            position = self.base + len(records)
            if not cut_short:
                f.seek(offset + _RECORD.size)
                payload = f.read(length)
                if zlib.crc32(payload) != crc or length < _PAYLOAD.size:
                    # the last record with the end of its bytes zero through the file's
                    # end: a write whose tail never reached the disk (the file's size did)
                    if self._last_nonzero() >= offset + _RECORD.size + length - 1:
                        raise self._corrupt(
                            f"the checksum of record {position} (byte {offset}) fails"
                        )
                    cut_short = True
            if cut_short:
                self.dropped += 1
                f.seek(offset)
                f.truncate()
                self._sync()
                break
            index, digest = _PAYLOAD.unpack_from(payload)[:2]
            if index != position:
                raise self._corrupt(f"record {position} (byte {offset}) has index {index}")
            records.append((offset, digest))
            offset += _RECORD.size + length
        return records

    def _record_marker_in_rest(self) -> bool:
        """Whether the file holds a record marker from its current position on."""
        f = self._file
        tail = b""
        while block := f.read(1 << 20):
            if _RECORD_MAGIC in tail + block:
                return True
            tail = block[-(len(_RECORD_MAGIC) - 1) :]
        return False

    def _last_nonzero(self) -> int:
        """The offset of the file's last byte that is not zero (-1: none)."""
        f = self._file
        end = f.seek(0, os.SEEK_END)
        while end > 0:
            start = max(0, end - (1 << 20))
            f.seek(start)
            block = f.read(end - start).rstrip(b"\0")
            if block:
                return start + len(block) - 1
            end = start
        return -1

    def _zeros_from(self, offset: int) -> bool:
        """Whether the file holds only zero bytes from ``offset`` on (an unwritten tail)."""
        f = self._file
        f.seek(offset)
        while block := f.read(1 << 20):
            if block.count(0) != len(block):
                return False
        return True

    def _read_record(self, offset: int, index: int) -> Evaluation:
        f = self._file
        f.seek(offset)
        magic, crc, length = _RECORD.unpack(f.read(_RECORD.size))
        payload = f.read(length)
        if magic != _RECORD_MAGIC or zlib.crc32(payload) != crc:
            raise self._corrupt(f"record {index} (byte {offset}) changed since the log was opened")
        _, _, value, flags, seconds, state_length = _PAYLOAD.unpack_from(payload)
        state_end = _PAYLOAD.size + state_length
        state = json.loads(payload[_PAYLOAD.size : state_end])
        gradient = np.frombuffer(payload[state_end:], dtype="<f8").astype(np.float64)
        return Evaluation(value, gradient, bool(flags & _FAILED), state, seconds)


class FileOptimizerState:
    """:class:`greedygp._optimize.OptimizerStateStore` in a file beside a log.

    Parameters
    ----------
    path : path-like
        The state file (``output_<j>.state``); absent until the first save.
    fingerprint : dict
        The fit's fingerprint with ``output`` (as in the log's header); a file with
        another one is refused.
    log : FileEvaluationLog
        The open log the states' positions refer to.

    Attributes
    ----------
    interval : float
        Least seconds between two saves (:data:`STATE_INTERVAL` when made).
    saves, loads : int
    """

    def __init__(self, path: str | os.PathLike, fingerprint: dict, log: FileEvaluationLog) -> None:
        self.path = Path(path)
        self.fingerprint = json.loads(json.dumps(fingerprint, sort_keys=True))
        self.log = log
        self.interval = float(STATE_INTERVAL)
        self.saves = self.loads = 0

    def save(self, key: bytes, state: OptimizerState) -> None:
        meta = {
            **state.meta,
            "fingerprint": self.fingerprint,
            "key": key.hex(),
            "log_position": self.log.cursor,
            "log_elapsed": self.log.elapsed,
            "scipy": _scipy_version(),  # (the key holds it too, as a digest)
        }
        write_atomically(self.path, _state_bytes(meta, state.arrays))
        self.saves += 1

    def read(self) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """The file's arrays and meta (fingerprint checked), or ``None`` when absent."""
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files}
            meta = json.loads(arrays.pop("meta").tobytes())
            if not isinstance(meta, dict) or not {"fingerprint", "key", "log_position"} <= set(
                meta
            ):
                raise ValueError("its meta entry is incomplete")
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            raise CheckpointError(
                f"{self.path}: unreadable optimizer state ({exc}); {self._remedy()}"
            ) from exc
        if meta["fingerprint"] != self.fingerprint:
            raise _OtherFitError(
                f"{self.path} was written for another fit "
                f"({_differences(meta['fingerprint'], self.fingerprint)}); use another "
                "checkpoint directory or remove this one"
            )
        return arrays, meta

    def load(
        self, key: bytes, check: Callable[[OptimizerState], None] | None = None
    ) -> OptimizerState | None:
        found = self.read()
        if found is None or found[1]["key"] != key.hex():  # none, or another run's
            if self.log.cursor < self.log.base:
                # a compacted log: without this state the fit cannot go on, and starting
                # afresh would throw its records away
                raise self._unusable(found)
            return None
        state = OptimizerState(*found)
        if check is not None:
            try:
                check(state)  # before the log moves: a refused state leaves it as it was
            except ValueError as exc:
                raise CheckpointError(f"{self.path}: {exc}; {self._remedy()}") from exc
        self.log.seek(int(state.meta["log_position"]), state.meta.get("log_elapsed"))
        self.loads += 1
        return state

    def _remedy(self) -> str:
        """What to do about a state file that is refused (depends on its log)."""
        directory = str(self.path.parent)
        if self.log is not None and self.log.base > 0:
            return (
                f"its log {self.log.path.name} was compacted at evaluation {self.log.base} "
                "and cannot resume the fit without it: put back the state saved with the "
                f"log, or remove the checkpoint directory {directory!r} to start afresh"
            )
        return (
            "remove it (the fit then replays its evaluation log) or the checkpoint "
            f"directory {directory!r} to start afresh"
        )

    def _unusable(
        self, found: tuple[dict[str, np.ndarray], dict[str, Any]] | None
    ) -> CheckpointError:
        """The refusal of a compacted log whose state is missing or another run's."""
        name, scipy_now = self.path.name, _scipy_version()
        saved_under = None if found is None else found[1].get("scipy")
        if found is None:
            why = f"its optimizer state {name} is missing"
            fix = "put back the state saved with the log"
        elif isinstance(saved_under, str) and saved_under != scipy_now:
            # the run's key holds SciPy's version: another SciPy's state is never used
            why = (
                f"its optimizer state {name} was written under SciPy {saved_under} and this "
                f"is SciPy {scipy_now} (a state is used only by the SciPy that wrote it)"
            )
            fix = f"install SciPy {saved_under} to resume the fit"
        else:
            why = (
                f"its optimizer state {name} was saved by another run: its key (SciPy's "
                f"version, this is SciPy {scipy_now}; the start, the bounds and the "
                "options) is not this run's"
            )
            fix = (
                "install the SciPy the state was written with (a state saved before "
                "greedygp recorded SciPy's version does not name it), or put back the "
                "state saved with the log"
            )
        return self.log._compacted_error(why, fix)


def _fit_json(directory: Path) -> dict[str, Any]:
    """The object in a checkpoint's ``fit.json`` (for :func:`compact` and :func:`rekey`)."""
    try:
        stored = json.loads((directory / "fit.json").read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{directory}: no readable fit.json ({exc})") from exc
    if not isinstance(stored, dict):
        raise CheckpointError(
            f"{directory}: no readable fit.json (a JSON {type(stored).__name__}, not an object)"
        )
    return stored


def _output_files(directory: Path, suffix: str) -> list[tuple[Path, int]]:
    """The checkpoint's ``output_<j><suffix>`` files and their ``j``, all checked first.

    Raises
    ------
    CheckpointError
        For a file that matches ``output_*<suffix>`` without a plain output number
        (``output_old.log``): no fit writes it, and nothing has been changed yet.
    """
    found = []
    for path in sorted(directory.glob(f"output_*{suffix}")):
        number = path.name[len("output_") : -len(suffix)]
        if not (number.isascii() and number.isdigit() and number == str(int(number))):
            raise CheckpointError(
                f"{path}: not a file of this checkpoint (a fit writes output_<j>{suffix} "
                f"for output j = 0, 1, ...); move it out of {str(directory)!r} and run "
                "again (no file has been changed)"
            )
        found.append((path, int(number)))
    return found


def _under_either(
    open_with: Callable[[dict[str, Any]], T], old: dict[str, Any], new: dict[str, Any],
    output: int,
) -> T:
    """``open_with`` output ``output``'s fingerprint under ``old``, else under ``new``.

    For :func:`rekey`: a file that a rekey cut short has rewritten already carries the
    new fingerprint. A file under neither is refused with the old fingerprint's error.
    """
    try:
        return open_with({**old, "output": output})
    except _OtherFitError as refused:
        try:
            return open_with({**new, "output": output})
        except _OtherFitError:
            raise refused from None


def _read_state(
    path: Path, fingerprint: dict[str, Any]
) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """The arrays and meta of the state file ``path`` of this fingerprint (no log needed)."""
    return FileOptimizerState(path, fingerprint, None).read()  # type: ignore[arg-type]


def compact(directory: str | os.PathLike) -> list[dict[str, Any]]:
    """Drop from each log of a checkpoint the evaluations before its optimizer state.

    A FITC fit that learns its pseudo-inputs logs ``m d + d + 2`` floats per
    evaluation; a resumed fit that finds an optimizer state goes on from it and
    never reads the records before the state's position. This rewrites each
    ``output_<j>.log`` that has an ``output_<j>.state`` to hold only the records
    from that position on (a ``GGPELOG2`` header; atomically), so that the
    directory can be moved or kept at a few MB. A fit resumed from it ends bitwise
    as an uninterrupted one. Logs without a state, and states without a log (a
    resumed fit starts that log at the state), are left as they are.

    Parameters
    ----------
    directory : str or path-like
        A checkpoint directory no fit has open (:class:`CheckpointBusyError`
        otherwise).

    Returns
    -------
    list of dict
        Per compacted log: ``output``, ``position`` (its new first record),
        ``bytes_before`` and ``bytes_after``.

    Raises
    ------
    CheckpointError
        When ``fit.json`` is missing or holds no JSON object, a file is named like
        a log or a state without being one (checked before anything is written), or
        a log or state is refused.
    """
    directory = Path(directory)
    fingerprint = _fit_json(directory)
    done = []
    for state_path, output in _output_files(directory, ".state"):
        log_path = directory / f"output_{output}.log"
        if not log_path.is_file():
            continue  # no records to drop; opening the log would create it
        with FileEvaluationLog(log_path, {**fingerprint, "output": output}) as log:
            found = FileOptimizerState(state_path, {**fingerprint, "output": output}, log).read()
            if found is None:
                continue
            position = int(found[1]["log_position"])
            before = log._opened_size  # (an empty file has been given its header since)
            # the records from the state's position on, byte for byte (they carry their
            # positions), after a header that starts there; none when the state lies
            # outside the records (a resumed fit then evaluates from the state on)
            kept = b""
            first = position - log.base
            if 0 <= first < len(log._records):
                log._file.seek(log._records[first][0])
                kept = log._file.read()
            write_atomically(log_path, _header_bytes(log._header_json, position) + kept)
            done.append({"output": output, "position": position, "bytes_before": before,
                         "bytes_after": log_path.stat().st_size})
    return done


def rekey(directory: str | os.PathLike) -> dict[str, Any]:
    """Move a checkpoint to the package code that runs now, keeping every record and state.

    A checkpoint's ``fit.json``, log headers and optimizer states hold a SHA-256 of the
    package's Python sources, and a fit refuses a checkpoint of other code: an edit
    could change the values its records hold. When a later commit is known to compute
    the same numbers for this kind of fit, this rewrites the code digest and library
    version in ``fit.json``, in each ``output_<j>.log`` header and in each
    ``output_<j>.state``'s fingerprint (atomically, file by file) and keeps the records
    and the states' arrays as they are. A resumed fit still checks each record's
    argument digest, so a path that departs from the log drops the records from there
    and evaluates for real; a state is used only by the run it was saved for (its key:
    SciPy's version, the start, the bounds and the caps).

    Every file is read and checked before the first one is written, so a refused
    checkpoint is left as it was. ``fit.json`` is written last; a rekey cut short
    (killed) leaves some logs and states under the new fingerprint and ``fit.json``
    under the old one, which no fit opens, and running rekey again (it accepts a
    file already rewritten) completes it.

    Parameters
    ----------
    directory : str or path-like
        A checkpoint directory no fit has open (:class:`CheckpointBusyError`
        otherwise: every log is held while the files are rewritten).

    Returns
    -------
    dict
        ``directory``, ``old_code`` and ``new_code`` (the digests), ``logs`` and
        ``states`` (the files that now carry the new digest, rewritten by this call
        or by the rekey it completes).

    Raises
    ------
    CheckpointError
        When ``fit.json`` is missing, holds no JSON object or no code digest, a file
        is named like a log or a state without being one, or a log or state is
        refused (another fit's, corrupted); nothing has been written then.
    """
    directory = Path(directory)
    fit_path = directory / "fit.json"
    stored = _fit_json(directory)
    if not isinstance(stored.get("code"), str):
        raise CheckpointError(
            f"{fit_path}: no code digest ('code'): not a greedygp checkpoint that rekey "
            "can move (no file has been changed)"
        )
    new = {**stored, "code": _source_digest(), "library": f"greedygp {__version__}"}
    log_files = _output_files(directory, ".log")
    state_files = _output_files(directory, ".state")
    opened: list[tuple[Path, int, FileEvaluationLog]] = []
    states: list[tuple[Path, int, dict[str, np.ndarray], dict[str, Any]]] = []
    try:
        # read and check everything (holding every log) before writing anything
        for path, output in log_files:
            log = _under_either(functools.partial(FileEvaluationLog, path), stored, new, output)
            opened.append((path, output, log))
        for path, output in state_files:
            found = _under_either(functools.partial(_read_state, path), stored, new, output)
            if found is not None:
                states.append((path, output, *found))
        for path, output, log in opened:
            text = json.dumps({**new, "output": output}, sort_keys=True).encode()
            if log._header_json != text:
                # the records after the old header, byte for byte, behind the new one
                log._file.seek(len(_header_bytes(log._header_json, log.base)))
                records = log._file.read()
                write_atomically(path, _header_bytes(text, log.base) + records)
        for path, output, arrays, meta in states:
            # the state's meta names the fit it belongs to: without this, the rekeyed
            # fit refuses its state ("written for another fit")
            fingerprint = json.loads(json.dumps({**new, "output": output}, sort_keys=True))
            if meta["fingerprint"] != fingerprint:
                meta["fingerprint"] = fingerprint
                write_atomically(path, _state_bytes(meta, arrays))
        if new != stored:
            write_atomically(fit_path, json.dumps(new, indent=1, sort_keys=True).encode())
    finally:
        for _, _, log in opened:
            log.close()
    for path, output, _ in opened:  # the rewritten logs open with the new fingerprint
        FileEvaluationLog(path, {**new, "output": output}).close()
    return {"directory": str(directory), "old_code": stored["code"], "new_code": new["code"],
            "logs": [str(p) for p, _, _ in opened], "states": [str(p) for p, *_ in states]}
