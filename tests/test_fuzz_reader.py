"""Seeded mutation fuzzing of the Python model-file reader.

atheris (coverage-guided) is not part of the test environment, so this is a
deterministic mutation loop over valid files: bit flips, byte overwrites with
boundary values, truncations, insertions, header fields set to extreme sizes,
and JSON metadata mutations, each re-signed with a valid CRC half of the time so
that the mutation reaches the checks behind the checksum. The reader must either
raise :class:`ModelFileError` or return contents that predict without error;
any other exception (or a hang) is a bug. The fast test runs a few thousand
cases; the ``slow`` one runs a longer campaign.
"""

from __future__ import annotations

import json
import struct
import warnings
import zlib

import numpy as np
import pytest

from greedygp.kernels import Hyperparameters
from greedygp.model_file import (
    ModelFileContents,
    ModelFileError,
    OutputPredictor,
    decode_model,
    encode_model,
)
from greedygp.predictor import predict as predict_output

INTERESTING_U64 = [0, 1, 7, 8, 63, 64, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**63, 2**64 - 1]
INTERESTING_F64 = [0.0, -0.0, 1e308, -1e308, 5e-324, np.inf, -np.inf, np.nan, 1e154, 709.8, -745.2]


def pick(values: list, rng: np.random.Generator):
    """One of ``values`` as the Python number it is (no numpy conversion)."""
    return values[int(rng.integers(len(values)))]


def seeds() -> list[bytes]:
    """Valid files: with and without variance factors, one and several outputs."""
    rng = np.random.default_rng(0)
    files = []
    for m, d, k, variance in [(3, 2, 1, True), (4, 3, 2, False), (2, 1, 3, True)]:
        outputs = []
        for _ in range(k):
            A = rng.standard_normal((m, m))
            chol = np.linalg.cholesky(A @ A.T + m * np.eye(m))
            outputs.append(
                OutputPredictor(
                    Hyperparameters(rng.standard_normal(d), 0.2, -1.5),
                    rng.standard_normal((m, d)),
                    rng.standard_normal(m),
                    chol if variance else None,
                    0.5 * chol if variance else None,
                    0.1,
                    2.0,
                )
            )
        metadata = {
            "library": "greedygp",
            "estimator": "SparseGPRegressor",
            "params": {"n_active": m},
            "n_samples": 10,
            "y_2d": k > 1,
            "feature_names": [f"x{i}" for i in range(d)],
            "target_names": [f"t{j}" for j in range(k)],
            "outputs": [{"active_set": [0, 1], "nll_trace": [1.0, 0.5]} for _ in range(k)],
        }
        files.append(
            encode_model(
                ModelFileContents(rng.standard_normal(d), rng.uniform(1, 2, d), outputs, metadata)
            )
        )
    return files


def resign(data: bytes) -> bytes:
    """Make the size field and the CRC consistent, so later checks are reached."""
    if len(data) < 64:
        return data
    data = bytearray(data)
    struct.pack_into("<Q", data, 16, len(data))
    body = bytes(data[:-8])
    return body + struct.pack("<II", zlib.crc32(body) & 0xFFFFFFFF, 0)


def mutate_metadata(data: bytes, rng: np.random.Generator) -> bytes:
    """Replace the metadata JSON by a mutated object (wrong types, lengths, nesting)."""
    if len(data) < 64:
        return data
    (size,) = struct.unpack_from("<Q", data, 40)
    try:
        meta = json.loads(data[64 : 64 + size])
    except ValueError:
        return data
    if not isinstance(meta, dict):
        meta = {}
    keys = list(meta) or ["params"]
    key = keys[rng.integers(len(keys))]
    choices = [None, [], {}, "x", -1, 1.5, True, [None], [[]], {"a": {}}, 2**70, [1] * 50]
    meta[key] = choices[rng.integers(len(choices))]
    if rng.random() < 0.2:
        meta = [meta] if rng.random() < 0.5 else choices[rng.integers(len(choices))]
    text = json.dumps(meta).encode()
    pad = (-len(text)) % 8
    start = 64 + size + (-size) % 8
    out = bytearray(data[:64] + text + b"\0" * pad + data[start:])
    struct.pack_into("<Q", out, 40, len(text))
    struct.pack_into("<Q", out, 16, len(out))
    return bytes(out)


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(8))
        if not buf:
            break
        pos = int(rng.integers(len(buf)))
        if kind == 0:  # bit flip
            buf[pos] ^= 1 << int(rng.integers(8))
        elif kind == 1:  # boundary byte
            buf[pos] = int(rng.choice([0, 1, 0x7F, 0x80, 0xFF]))
        elif kind == 2:  # truncate
            del buf[pos:]
        elif kind == 3:  # insert
            buf[pos:pos] = bytes(rng.integers(0, 256, int(rng.integers(1, 17)), dtype=np.uint8))
        elif kind == 4 and len(buf) >= 64:  # a header size field set to an extreme value
            offset = int(rng.choice([16, 28, 32, 40]))
            value = pick(INTERESTING_U64, rng)
            if offset in (28, 32):
                struct.pack_into("<I", buf, offset, value & 0xFFFFFFFF)
            else:
                struct.pack_into("<Q", buf, offset, value)
        elif kind == 5 and len(buf) >= 16:  # a double set to a boundary value
            pos -= pos % 8
            pos = min(pos, len(buf) - 8)
            struct.pack_into("<d", buf, pos, pick(INTERESTING_F64, rng))
        elif kind == 6:  # an n_active-sized u64 somewhere in the body
            pos = min(pos - pos % 8, max(len(buf) - 8, 0))
            if len(buf) >= pos + 8:
                struct.pack_into("<Q", buf, pos, pick(INTERESTING_U64, rng))
        else:
            buf = bytearray(mutate_metadata(bytes(buf), rng))
    out = bytes(buf)
    return resign(out) if rng.random() < 0.5 else out


def exercise(data: bytes) -> None:
    """Decode; if accepted, predict the mean (and variance where present)."""
    try:
        contents = decode_model(data, "fuzz")
    except ModelFileError:
        return
    x = np.zeros((2, contents.n_features))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        for out in contents.outputs:
            predict_output(out, x, return_var=out.chol_active is not None)


def campaign(n_cases: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    corpus = seeds()
    accepted = 0
    for case in range(n_cases):
        data = mutate(corpus[case % len(corpus)], rng)
        try:
            exercise(data)
        except Exception as exc:  # noqa: BLE001 - anything but ModelFileError is a finding
            raise AssertionError(
                f"case {case} (seed {seed}): {type(exc).__name__}: {exc}; input {data[:96].hex()}"
            ) from exc
        accepted += 1
    return accepted


def test_seeds_are_valid_files():
    for data in seeds():
        exercise(data)
        assert decode_model(data).outputs


def test_mutated_files_raise_only_model_file_errors():
    assert campaign(3000, seed=1) == 3000


@pytest.mark.slow
def test_mutated_files_raise_only_model_file_errors_long_campaign():
    for seed in range(2, 7):
        campaign(20000, seed=seed)
