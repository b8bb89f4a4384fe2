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
    by the first fit is kept here and reused, so that the refit retraces it.
``output_<j>.log``
    Output ``j``'s evaluations. A header (magic ``GGPELOG1``, length, CRC-32,
    the fingerprint as JSON with ``output = j``) and then one record per
    evaluation, each ``b"GGPR"``, CRC-32 of the payload, payload length (u64)
    and the payload: evaluation index (u64), the 32-byte SHA-256 digest of the
    argument and its context, value (f64), flags (u32; 1 = the evaluation raised
    ``LinAlgError``), seconds it took (f64), the length of a JSON object of the
    state it changed (u32) and that object, then the gradient (f64 each). All
    little-endian. Every record is written with one ``write`` and then flushed
    and ``fsync``-ed.

Crash safety: a record cut short by a kill (fewer bytes than its header
announces, or a tail of zero bytes) is dropped when the log is opened, and the
file is truncated to the last whole record; a record whose checksum fails, whose
index is out of sequence, or whose length (or the header's) reaches past a later
record's marker, is corruption and raises a
:class:`CheckpointError` (never misread). A log is locked (``flock``) while a fit
has it open: a second fit on the same directory at the same time gets a
:class:`CheckpointBusyError` instead of writing into it. A record whose digest differs from
the argument being evaluated means the fit took another path (different
threads can round differently): that record and all after it are dropped and
the fit evaluates for real from there.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import struct
import zlib
from collections.abc import Callable
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: logs are not locked against a second process
    fcntl = None  # type: ignore[assignment]

from ._optimize import Evaluation
from ._version import __version__
from .model_file import write_atomically

__all__ = ["CheckpointBusyError", "CheckpointError", "FileEvaluationLog", "FitCheckpoint"]

FORMAT_VERSION = 1
_HEADER_MAGIC = b"GGPELOG1"
_HEADER = struct.Struct("<8sQI")  # magic, JSON length, CRC-32 of the JSON
_RECORD_MAGIC = b"GGPR"
_RECORD = struct.Struct("<4sIQ")  # magic, CRC-32 of the payload, payload length
_PAYLOAD = struct.Struct("<Q32sdIdI")  # index, digest, value, flags, seconds, state length
_FAILED = 1

#: estimator parameters that do not change what a fit computes
UNFINGERPRINTED_PARAMS = frozenset(
    {"checkpoint", "callback", "verbose", "n_jobs", "blas_threads", "prior_mean"}
)


class CheckpointError(ValueError):
    """A checkpoint written for another fit, or a corrupted one."""


class CheckpointBusyError(CheckpointError):
    """An evaluation log that another fit (another process) has open."""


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
        stored = None
        if path.is_file():
            try:
                stored = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                raise CheckpointError(
                    f"{path}: unreadable ({exc}); remove it to start afresh"
                ) from exc
            if not isinstance(stored, dict):
                raise CheckpointError(
                    f"{path}: unreadable (a JSON {type(stored).__name__}, not an object); "
                    "remove it to start afresh"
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
        else:
            seed = int(draw_seed(random_state))
            write_atomically(
                path, json.dumps({**fingerprint, "seed": seed}, indent=1, sort_keys=True).encode()
            )
        self.seed = int(seed)
        self.fingerprint = {**fingerprint, "seed": self.seed}

    def log(self, output: int) -> FileEvaluationLog:
        """Output ``output``'s evaluation log (opened, replay cursor at its start)."""
        return FileEvaluationLog(
            self.directory / f"output_{int(output)}.log", {**self.fingerprint, "output": output}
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
    replayed, evaluated, dropped : int
        Evaluations answered from the file, computed and appended, and records
        dropped (a cut-short tail when opened, or a digest mismatch).
    replayed_seconds : float
        Seconds the replayed evaluations took when they were computed.
    """

    def __init__(self, path: str | os.PathLike, fingerprint: dict) -> None:
        self.path = Path(path)
        self.replayed = self.evaluated = self.dropped = 0
        self.replayed_seconds = 0.0
        header_json = json.dumps(fingerprint, sort_keys=True).encode()
        exists = self.path.is_file() and self.path.stat().st_size > 0
        self._file = open(self.path, "r+b" if exists else "w+b")  # noqa: SIM115 (kept open)
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise CheckpointBusyError(
                        f"{self.path} is open in another fit; wait for it to finish or use "
                        "another checkpoint directory"
                    ) from None
            start = self._read_header(header_json) if exists else None
            if start is None:  # new, or a header cut short by a kill
                self._file.seek(0)
                self._file.truncate()
                self._write(_HEADER.pack(_HEADER_MAGIC, len(header_json),
                                         zlib.crc32(header_json)) + header_json)
                start = self._file.tell()
            # (offset, digest) of every whole record, in order
            self._records: list[tuple[int, bytes]] = self._scan(start)
        except BaseException:
            self._file.close()
            raise
        self._cursor = 0

    # --- the EvaluationLog protocol -------------------------------------------------

    def next(self, digest: bytes) -> Evaluation | None:
        if self._cursor >= len(self._records):
            return None
        offset, stored = self._records[self._cursor]
        if stored != digest:  # another path from here on: those records are stale
            self.dropped += len(self._records) - self._cursor
            del self._records[self._cursor :]
            self._file.seek(offset)
            self._file.truncate()
            self._sync()
            return None
        evaluation = self._read_record(offset, self._cursor)
        self._cursor += 1
        self.replayed += 1
        self.replayed_seconds += evaluation.seconds
        return evaluation

    def append(self, digest: bytes, evaluation: Evaluation) -> None:
        if self._cursor != len(self._records):
            raise RuntimeError("append before the log's end: replay it first")
        state = json.dumps(evaluation.state, sort_keys=True).encode()
        gradient = np.ascontiguousarray(evaluation.gradient, dtype="<f8")
        payload = (
            _PAYLOAD.pack(
                self._cursor,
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
        self._cursor += 1
        self.evaluated += 1

    # --- file handling --------------------------------------------------------------

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> FileEvaluationLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._records)

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._sync()

    def _corrupt(self, what: str) -> CheckpointError:
        return CheckpointError(
            f"{self.path}: {what}; the evaluation log is corrupted: remove the checkpoint "
            f"directory {str(self.path.parent)!r} to start the fit afresh"
        )

    def _read_header(self, expected: bytes) -> int | None:
        """Offset of the first record, or ``None`` when the header was cut short."""
        f = self._file
        f.seek(0)
        head = f.read(_HEADER.size)
        if len(head) < _HEADER.size:
            if not _HEADER_MAGIC.startswith(head[: len(_HEADER_MAGIC)]):
                raise CheckpointError(f"{self.path} is not a greedygp evaluation log")
            return None
        magic, length, crc = _HEADER.unpack(head)
        if magic != _HEADER_MAGIC:
            raise CheckpointError(f"{self.path} is not a greedygp evaluation log")
        size = f.seek(0, os.SEEK_END)
        if _HEADER.size + length > size:
            # a header cut short by a kill has no records after it; a length field that
            # reaches past records is corrupted (rewriting the header would lose them)
            f.seek(_HEADER.size)
            if self._record_marker_in_rest():
                raise self._corrupt("the header's length field is wrong")
            return None
        f.seek(_HEADER.size)
        text = f.read(length)
        if zlib.crc32(text) != crc:
            raise self._corrupt("the header's checksum fails")
        if text != expected:
            stored = json.loads(text)
            raise CheckpointError(
                f"{self.path} was written for another fit "
                f"({_differences(stored, json.loads(expected))}); use another checkpoint "
                "directory or remove this one"
            )
        return _HEADER.size + length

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
                            f"the length of record {len(records)} (byte {offset}) is wrong"
                        )
                    cut_short = True
            if cut_short:
                self.dropped += 1
                f.seek(offset)
                f.truncate()
                self._sync()
                break
            payload = f.read(length)
            if zlib.crc32(payload) != crc or length < _PAYLOAD.size:
                raise self._corrupt(f"the checksum of record {len(records)} (byte {offset}) fails")
            index, digest = _PAYLOAD.unpack_from(payload)[:2]
            if index != len(records):
                raise self._corrupt(f"record {len(records)} (byte {offset}) has index {index}")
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
