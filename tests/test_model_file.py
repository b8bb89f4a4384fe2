"""Model files: round trip, and a clear error for every kind of broken file."""

import struct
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
    read_model,
    write_model,
)


def contents(m=6, d=3, k=2, variance=True):
    rng = np.random.default_rng(0)
    outs = []
    for _ in range(k):
        A = rng.standard_normal((m, m))
        chol = np.linalg.cholesky(A @ A.T + m * np.eye(m))
        hyp = Hyperparameters(rng.standard_normal(d), 0.3, -2.0)
        outs.append(
            OutputPredictor(
                hyp,
                rng.standard_normal((m, d)),
                rng.standard_normal(m),
                chol if variance else None,
                2 * chol if variance else None,
                1.5,
                2.5,
            )
        )
    return ModelFileContents(rng.standard_normal(d), rng.uniform(1, 2, d), outs, {"a": [1, 2]})


def test_round_trip_is_exact(tmp_path):
    original = contents()
    write_model(tmp_path / "m.ggp", original)
    back = read_model(tmp_path / "m.ggp")
    np.testing.assert_array_equal(back.x_mean, original.x_mean)
    for a, b in zip(original.outputs, back.outputs, strict=True):
        np.testing.assert_array_equal(a.active_inputs, b.active_inputs)
        np.testing.assert_array_equal(a.alpha, b.alpha)
        np.testing.assert_array_equal(a.chol_m, b.chol_m)
        np.testing.assert_array_equal(a.hyperparameters.to_vector(), b.hyperparameters.to_vector())
        assert (a.y_mean, a.y_scale) == (b.y_mean, b.y_scale)
    assert back.metadata == {"a": [1, 2]}


def test_mean_only_file_has_no_factors():
    back = decode_model(encode_model(contents(variance=False)))
    assert back.outputs[0].chol_active is None and not back.has_variance


def resign(data: bytes) -> bytes:
    """Recompute the CRC so that a deliberate change reaches the structural checks."""
    body = data[:-8]
    return body + struct.pack("<II", zlib.crc32(body) & 0xFFFFFFFF, 0)


def test_every_truncation_is_rejected():
    data = encode_model(contents(m=3, d=2, k=1))
    for cut in range(len(data)):
        with pytest.raises(ModelFileError):
            decode_model(data[:cut])


def test_every_bit_flip_is_rejected():
    data = bytearray(encode_model(contents(m=3, d=2, k=1)))
    for pos in range(0, len(data)):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << (pos % 8)
        with pytest.raises(ModelFileError):
            decode_model(bytes(flipped))


@pytest.mark.parametrize(
    "offset, fmt, value, message",
    [
        (8, "<I", 3, "unsupported format version 3"),
        (0, "<8s", b"GREEDYGQ", "bad magic"),
        (24, "<I", 7, "unknown kernel"),
        (12, "<I", 4, "unknown flags"),
        (28, "<I", 0, "n_features=0"),
    ],
)
def test_structural_errors_name_the_problem(offset, fmt, value, message):
    data = bytearray(encode_model(contents()))
    struct.pack_into(fmt, data, offset, value)
    with pytest.raises(ModelFileError, match=message):
        decode_model(resign(bytes(data)))


def test_non_finite_and_bad_factor_values_are_rejected():
    bad = contents()
    bad.outputs[1].alpha[2] = np.nan
    with pytest.raises(ModelFileError, match="non-finite value in output 1 alpha"):
        decode_model(encode_model(bad))
    bad = contents()
    bad.outputs[0].chol_m[1, 1] = -1.0
    with pytest.raises(ModelFileError, match="diagonal <= 0"):
        decode_model(encode_model(bad))


def test_checksum_and_length(tmp_path):
    data = encode_model(contents())
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        decode_model(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    with pytest.raises(ModelFileError, match="truncated or padded"):
        decode_model(data + b"\0" * 8)
    with pytest.raises(ModelFileError, match="no such model file"):
        read_model(tmp_path / "missing.ggp")
    with pytest.raises(ModelFileError, match="is a directory"):
        read_model(tmp_path)


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "m.ggp"
    write_model(target, contents())
    before = target.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_model(target, contents(m=9))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ggp"]


def test_extreme_log_hyperparameters_and_padding_are_rejected():
    bad = contents()
    bad.outputs[0].hyperparameters.log_lengthscale[0] = -800.0  # exp underflows to 0
    with pytest.raises(ModelFileError, match="overflow or vanish"):
        decode_model(encode_model(bad))
    bad = contents()
    object.__setattr__(bad.outputs[1].hyperparameters, "log_signal_var", 800.0)
    with pytest.raises(ModelFileError, match="overflow or vanish"):
        decode_model(encode_model(bad))
    good = contents()
    good.metadata = {"k": "x"}  # 10 bytes of JSON, 6 bytes of padding
    data = bytearray(encode_model(good))
    data[64 + 10] = 1
    with pytest.raises(ModelFileError, match="padding"):
        decode_model(resign(bytes(data)))
