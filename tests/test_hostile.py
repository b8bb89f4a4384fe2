"""Hostile inputs for the API, the CLI and the model file, each with its expected clear error.

Issue 9 lists the defects an attack on the library found; every one of them has a
case here (the defect number is in the test name). A case either expects a
``ValueError``/``ModelFileError`` whose message names the problem, one line on
stderr with a non-zero exit from the CLI, or the right answer where the old code
gave a confident wrong one.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import subprocess
import sys
import tracemalloc
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

import greedygp
from greedygp import SparseGPRegressor, realtime
from greedygp.model_file import (
    MAX_FILE_SIZE,
    ModelFileContents,
    ModelFileError,
    OutputPredictor,
    decode_model,
    read_model,
    write_model,
)


def toy(n: int = 120, d: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    return X, np.sin(X[:, 0]) + 0.5 * X[:, 1] + 0.01 * rng.normal(size=n)


def fitted(n_outputs: int = 1, **params) -> SparseGPRegressor:
    X, y = toy()
    Y = np.column_stack([y * (j + 1) for j in range(n_outputs)]) if n_outputs > 1 else y
    return SparseGPRegressor(n_active=20, n_em_iter=0, **params).fit(X, Y)


def resign(data: bytes) -> bytes:
    """Recompute the CRC so that a deliberate change reaches the checks after it."""
    body = data[:-8]
    return body + struct.pack("<II", zlib.crc32(body) & 0xFFFFFFFF, 0)


def with_metadata(data: bytes, metadata_json: bytes) -> bytes:
    """The model file ``data`` with its metadata replaced by the raw JSON bytes given."""
    (meta_size,) = struct.unpack_from("<Q", data, 40)
    start = 64 + meta_size + (-meta_size) % 8
    pad = (-len(metadata_json)) % 8
    body = bytearray(data[:64] + metadata_json + b"\0" * pad + data[start:])
    struct.pack_into("<Q", body, 40, len(metadata_json))
    struct.pack_into("<Q", body, 16, len(body))
    return resign(bytes(body))


# ------------------------------------------------ defect 3: extreme magnitudes
@pytest.mark.parametrize("factor", [1e-17, 1e-200, 1e154, 1e300])
def test_defect3_inputs_of_any_magnitude_standardise(factor):
    X, y = toy()
    reference = SparseGPRegressor(n_active=20, n_em_iter=0).fit(X, y).predict(X[:5])
    model = SparseGPRegressor(n_active=20, n_em_iter=0).fit(X * factor, y)
    np.testing.assert_allclose(model.predict(X[:5] * factor), reference, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("factor", [1e-17, 1e-140, 1e140])
def test_defect3_targets_of_any_representable_magnitude_are_modelled(factor, tmp_path):
    X, y = toy()
    # with EM: the old code called y * 1e-17 constant and learned a flat model
    reference = SparseGPRegressor(n_active=20, n_em_iter=2).fit(X, y).predict(X[:5])
    model = SparseGPRegressor(n_active=20, n_em_iter=2).fit(X, y * factor)
    # the same problem up to rounding; L-BFGS-B amplifies that a little
    np.testing.assert_allclose(model.predict(X[:5]) / factor, reference, rtol=1e-4)
    model.save(tmp_path / "m.ggp")  # and both loaders accept what it wrote
    back = greedygp.load(tmp_path / "m.ggp")
    np.testing.assert_array_equal(back.predict(X[:5]), model.predict(X[:5]))
    if realtime.is_available():
        with realtime.RealtimePredictor.load(tmp_path / "m.ggp") as rt:
            c_mean, c_latent, _ = rt.predict(X[0], variance=True)
        mean, std = model.predict(X[:1], return_std=True)
        np.testing.assert_allclose(c_mean, mean, rtol=1e-10)
        np.testing.assert_allclose(c_latent, std**2, rtol=1e-9)


@pytest.mark.parametrize(
    "which, factor, message",
    [
        ("y", 1e160, "y column 0 has standard deviation"),
        ("y", 1e-160, "y column 0 has standard deviation"),
        ("X", 1.5e308, "X column 0 has values up to"),
    ],
)
def test_defect3_unrepresentable_scales_fail_in_fit(which, factor, message):
    X, y = toy()
    X = X.copy()
    if which == "X":
        X[:, 0] = X[:, 0] / np.abs(X[:, 0]).max() * factor
    else:
        y = y * factor
    with pytest.raises(ValueError, match=message):
        SparseGPRegressor(n_active=20, n_em_iter=0).fit(X, y)


def test_defect3_a_column_is_constant_only_relative_to_its_magnitude():
    from greedygp.base import standardize_columns

    A = np.column_stack([np.full(5, 1e300), np.arange(5) * 1e-300, np.full(5, 3.0), np.zeros(5)])
    A[2, 0] = np.nextafter(1e300, np.inf)  # one ulp of spread is round-off: constant
    mean, scale = standardize_columns(A)
    np.testing.assert_allclose(scale[1], np.std(np.arange(5)) * 1e-300, rtol=1e-12)
    assert scale[0] == A[2, 0] and scale[2] == 3.0 and scale[3] == 1.0
    Z = (A - mean) / scale
    assert np.all(np.abs(Z[:, [0, 2, 3]]) <= 1e-15)


# ------------------------------------------- defect 10: hyperparameter values
@pytest.mark.parametrize(
    "params, message",
    [
        ({"lengthscale": np.nan}, "lengthscale must be finite and positive, got nan"),
        ({"lengthscale": np.inf}, "lengthscale must be finite and positive, got inf"),
        ({"lengthscale": [1.0, -1.0, 1.0]}, "lengthscale must be finite and positive, got -1.0"),
        ({"lengthscale": 0.0}, "lengthscale must be finite and positive, got 0.0"),
        ({"lengthscale": "wide"}, "lengthscale must be a number"),
        ({"lengthscale": 1e-320}, "lengthscale must be finite and positive and within"),
        ({"signal_var": np.inf}, "signal_var must be finite and positive, got inf"),
        ({"signal_var": np.nan}, "signal_var must be finite and positive, got nan"),
        ({"signal_var": -2.0}, "signal_var must be finite and positive, got -2.0"),
        ({"noise_var": np.nan}, "noise_var must be finite and positive, got nan"),
        ({"noise_var": np.inf}, "noise_var must be finite and positive, got inf"),
        ({"noise_var": 0.0}, "noise_var must be finite and positive, got 0.0"),
        ({"noise_var": 1e308}, "noise_var must be finite and positive and within"),
        ({"noise_var": None, "signal_var": "a"}, "signal_var must be a number"),
    ],
)
def test_defect10_non_finite_or_non_positive_hyperparameters_are_named(params, message):
    X, y = toy()
    with pytest.raises(ValueError, match=message):
        SparseGPRegressor(n_active=20, n_em_iter=0, **params).fit(X, y * 1e-3)


@pytest.mark.parametrize("cls", [greedygp.FITCRegressor, greedygp.ExactGPRegressor])
def test_defect10_every_estimator_validates_hyperparameters(cls):
    X, y = toy(40)
    for name in ("lengthscale", "signal_var", "noise_var"):
        with pytest.raises(ValueError, match=f"{name} must be finite and positive"):
            cls(**{name: np.nan}).fit(X, y)


@pytest.mark.parametrize(
    "cls", [SparseGPRegressor, greedygp.FITCRegressor, greedygp.ExactGPRegressor]
)
def test_targets_of_strings_are_refused_at_validation(cls):
    # scikit-learn's y_numeric converts object arrays only: a str y went on to a
    # UFuncTypeError in the standardisation
    X, y = toy(40)
    with pytest.raises(ValueError, match="y must hold real numbers, got dtype <U"):
        cls().fit(X, y.astype(str))
    with pytest.raises(ValueError, match="y must hold real numbers"):
        cls().fit(X, np.stack([y, y], axis=1).astype(str))


# --------------------------- defect 7: prediction from the numeric sections only
def model_bytes(tmp_path, n_outputs=2) -> bytes:
    fitted(n_outputs).save(tmp_path / "m.ggp")
    return (tmp_path / "m.ggp").read_bytes()


def metadata_of(data: bytes) -> dict:
    (meta_size,) = struct.unpack_from("<Q", data, 40)
    return json.loads(data[64 : 64 + meta_size])


def test_defect7_y_2d_false_on_a_two_output_file_still_predicts_both(tmp_path):
    data = model_bytes(tmp_path)
    meta = metadata_of(data)
    meta["y_2d"] = False
    path = tmp_path / "lying.ggp"
    path.write_bytes(with_metadata(data, json.dumps(meta).encode()))
    X, _ = toy(5, seed=1)
    assert greedygp.load(path).predict(X).shape == (5, 2)
    np.testing.assert_array_equal(
        greedygp.load(path).predict(X), greedygp.load(tmp_path / "m.ggp").predict(X)
    )


def test_defect7_an_unknown_estimator_name_loads_with_a_warning(tmp_path):
    data = model_bytes(tmp_path)
    meta = metadata_of(data)
    meta["estimator"] = "SparseGPRegresor"
    path = tmp_path / "misspelt.ggp"
    path.write_bytes(with_metadata(data, json.dumps(meta).encode()))
    X, _ = toy(5, seed=1)
    with pytest.warns(UserWarning, match="unknown estimator 'SparseGPRegresor'"):
        model = greedygp.load(path)
    np.testing.assert_array_equal(model.predict(X), greedygp.load(tmp_path / "m.ggp").predict(X))


BAD_METADATA = [
    (b"[]", "must be a JSON object, not list"),
    (b'"text"', "must be a JSON object, not str"),
    (b"null", "must be a JSON object, not NoneType"),
    (b'{"params": null}', "'params' must be an object"),
    (b'{"params": {"n_active": [1]}}', "'params' must be an object of numbers"),
    (b'{"outputs": "x"}', "'outputs' must be a list of objects"),
    (b'{"outputs": [{}, {}, {}]}', "'outputs' has 3 entries for 2 outputs"),
    (b'{"outputs": [{"nll_trace": "x"}, {}]}', r"outputs\[0\].nll_trace must be a list"),
    (b'{"outputs": [{}, {"active_set": [-1]}]}', r"outputs\[1\].active_set"),
    (b'{"outputs": [{"negative_log_likelihood": "1"}, {}]}', "negative_log_likelihood"),
    (b'{"outputs": [{"fit_time": [1]}, {}]}', "fit_time must be a finite number"),
    (b'{"feature_names": ["a"]}', "'feature_names' has 1 names for 3 columns"),
    (b'{"feature_names": ["a", "a", "b"]}', "'feature_names' repeats a name"),
    (b'{"target_names": [1, 2]}', "'target_names' must be a list of strings"),
    (b'{"estimator": 7}', "'estimator' must be a string"),
    (b'{"n_samples": -3}', "'n_samples' must be a non-negative integer"),
    (b'{"n_samples": "many"}', "'n_samples' must be a non-negative integer"),
    (b'{"n_samples_seen": 1.5}', "'n_samples_seen' must be a non-negative integer"),
    (b'{"y_2d": "yes"}', "'y_2d' must be true or false"),
    (b'{"a": ' * 40 + b"1" + b"}" * 40, "nested more than 32 levels"),
    (b"[" * 100000 + b"]" * 100000, "nested too deeply|must be a JSON object"),
    (b'{"n_samples": 1' + b"0" * 5000 + b"}", "not valid UTF-8 JSON"),
    (b'{"a": "\xff"}'.replace(b"\\xff", b"\xff"), "not valid UTF-8 JSON"),
]


@pytest.mark.parametrize("metadata, message", BAD_METADATA)
def test_defect7_metadata_of_the_wrong_shape_is_a_model_file_error(tmp_path, metadata, message):
    data = with_metadata(model_bytes(tmp_path), metadata)
    with pytest.raises(ModelFileError, match=message):
        decode_model(data)
    path = tmp_path / "bad.ggp"
    path.write_bytes(data)
    with pytest.raises(ModelFileError, match=message):
        greedygp.load(path)


def test_defect7_the_writer_refuses_metadata_it_could_not_read_back(tmp_path):
    model = fitted()
    contents = ModelFileContents(
        model.x_mean_, model.x_scale_, model.predictors_, {"outputs": [{}, {}]}
    )
    with pytest.raises(ModelFileError, match="'outputs' has 2 entries for 1 outputs"):
        write_model(tmp_path / "m.ggp", contents)
    assert not (tmp_path / "m.ggp").exists()


# ------------------------------------------------ defect 8: reading the file
def test_defect8_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.ggp"
    os.mkfifo(fifo)
    code = (
        "import sys\n"
        "from greedygp.model_file import read_model, ModelFileError\n"
        "try:\n    read_model(sys.argv[1])\n"
        "except ModelFileError as exc:\n    print(exc)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, str(fifo)], capture_output=True, text=True, timeout=60
    )
    assert "not a regular file" in run.stdout, run.stderr


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero on this system")
def test_defect8_dev_zero_is_refused_without_reading():
    with pytest.raises(ModelFileError, match="not a regular file"):
        read_model("/dev/zero")


def test_defect8_a_directory_and_a_missing_file_are_named(tmp_path):
    with pytest.raises(ModelFileError, match="is a directory"):
        read_model(tmp_path)
    with pytest.raises(ModelFileError, match="no such model file"):
        read_model(tmp_path / "absent.ggp")


def test_defect8_the_header_is_checked_before_the_body_is_read(tmp_path):
    """A huge file with a bad magic or a size claim over the limit costs no memory."""
    big = tmp_path / "big.ggp"
    with open(big, "wb") as handle:
        handle.write(b"NOTAMODEL" + b"\0" * 55)
        handle.truncate(1 << 30)  # sparse: 1 GiB of size, no disk
    tracemalloc.start()
    try:
        with pytest.raises(ModelFileError, match="bad magic"):
            read_model(big)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    good = model_bytes(tmp_path)
    claim = bytearray(good)
    struct.pack_into("<Q", claim, 16, MAX_FILE_SIZE + 8)
    big.write_bytes(bytes(claim))
    with pytest.raises(ModelFileError, match="more than the limit"):
        read_model(big)
    with pytest.raises(ModelFileError, match="more than the limit of 100"):
        read_model(tmp_path / "m.ggp", max_size=100)
    padded = tmp_path / "padded.ggp"
    padded.write_bytes(good + b"\0" * 8)
    with pytest.raises(ModelFileError, match="truncated or padded"):
        read_model(padded)


def test_defect8_reading_costs_about_the_file_once_more_than_the_arrays(tmp_path):
    """The CRC runs on the buffer in place: no copy of the whole file."""
    rng = np.random.default_rng(0)
    m, d = 20000, 20
    out = OutputPredictor(
        greedygp.kernels.Hyperparameters(np.zeros(d), 0.0, -2.0),
        rng.normal(size=(m, d)),
        rng.normal(size=m),
        None,
        None,
    )
    write_model(tmp_path / "m.ggp", ModelFileContents(np.zeros(d), np.ones(d), [out], {}))
    size = (tmp_path / "m.ggp").stat().st_size
    tracemalloc.start()
    try:
        read_model(tmp_path / "m.ggp")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # the file's buffer (1x) and the arrays decoded from it (1x); the old reader had 3x
    assert peak < 2.3 * size, (peak, size)


# ------------------------------------ defect 6 and 9: writing the file safely
@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_defect6_a_new_file_honours_the_umask(tmp_path, umask_022):
    fitted().save(tmp_path / "m.ggp")
    assert stat.S_IMODE((tmp_path / "m.ggp").stat().st_mode) == 0o644
    os.umask(0o077)
    fitted().save(tmp_path / "private.ggp")
    assert stat.S_IMODE((tmp_path / "private.ggp").stat().st_mode) == 0o600


def test_defect6_overwriting_keeps_the_existing_mode(tmp_path, umask_022):
    path = tmp_path / "m.ggp"
    path.write_bytes(b"old")
    path.chmod(0o640)
    fitted().save(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert greedygp.load(path).n_features_in_ == 3


def test_defect6_a_symlink_is_written_through(tmp_path):
    target_dir = tmp_path / "store"
    target_dir.mkdir()
    target = target_dir / "model-v1.ggp"
    target.write_bytes(b"old")
    link = tmp_path / "current.ggp"
    link.symlink_to(target)
    fitted().save(link)
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert greedygp.load(target).n_features_in_ == 3
    assert sorted(p.name for p in target_dir.iterdir()) == ["model-v1.ggp"]
    dangling = tmp_path / "next.ggp"
    dangling.symlink_to(target_dir / "model-v2.ggp")
    fitted().save(dangling)
    assert dangling.is_symlink() and (target_dir / "model-v2.ggp").is_file()


def test_defect9_a_full_disk_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "m.ggp"
    fitted().save(path)
    before = path.read_bytes()

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        fitted(2).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ggp"]


def test_defect9_temporary_files_of_killed_writers_are_removed(tmp_path):
    path = tmp_path / "m.ggp"
    code = (
        "import os, sys, signal\n"
        "import greedygp.model_file as mf\n"
        "real = os.replace\n"
        "def die(*a):\n    os.kill(os.getpid(), signal.SIGKILL)\n"
        "os.replace = die\n"
        "import numpy as np\n"
        "from greedygp.kernels import Hyperparameters\n"
        "out = mf.OutputPredictor(Hyperparameters(np.zeros(2), 0.0, -1.0), np.ones((1, 2)),"
        " np.ones(1), None, None)\n"
        "mf.write_model(sys.argv[1], mf.ModelFileContents(np.zeros(2), np.ones(2), [out], {}))\n"
    )
    run = subprocess.run([sys.executable, "-c", code, str(path)], timeout=60)
    assert run.returncode == -9
    leftovers = [p.name for p in tmp_path.iterdir()]
    assert len(leftovers) == 1 and leftovers[0].endswith(".tmp")
    # a temporary file of a writer that is still running is left alone
    alive = tmp_path / f".m.ggp.{os.getppid()}-0000.tmp"
    alive.write_bytes(b"in progress")
    fitted().save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["m.ggp", alive.name])


# ----------------------------------------------- defect 4: small length scales
@pytest.mark.parametrize("offset", [5e-13, 2e-12, 1e-11])
def test_defect4_lengthscale_1e_10_next_to_an_active_point(offset):
    """The old GEMM formula saw either distance 0 or the prior here, whatever the offset."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (60, 3))
    X[:, 0] += 3.0
    y = np.sin(3 * X[:, 0]) + X[:, 1]
    model = SparseGPRegressor(n_active=10, n_em_iter=0, lengthscale=1e-10, noise_var=1e-4)
    model.fit(X, y)
    x = X[model.active_set_[0][0]] + offset
    out = model.predictors_[0]
    kernel = out.hyperparameters.kernel()
    z = kernel.scale(((x - model.x_mean_) / model.x_scale_)[None])
    diff = z.astype(np.longdouble) - kernel.scale(out.active_inputs).astype(np.longdouble)
    k = np.longdouble(kernel.signal_var) * np.exp(-np.sum(diff * diff, axis=1) / 2)
    expected = out.y_mean + out.y_scale * float(np.sum(k * out.alpha))
    assert model.predict(x[None])[0] == pytest.approx(expected, rel=1e-9, abs=1e-12)


# ------------------------------------------------------ the CLI (defects 5, 9)
@pytest.fixture
def csv_table(tmp_path):
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (150, 3))
    Y = np.column_stack([np.sin(X[:, 0]) + X[:, 1], np.cos(X[:, 2])])
    path = tmp_path / "train.csv"
    np.savetxt(path, np.hstack([X, Y]), delimiter=",", header="a,b,c,t1,t2", comments="")
    return path, X, Y


def run_cli(argv, capsys) -> tuple[int, str, str]:
    from greedygp.cli import main

    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, message: str) -> None:
    assert code != 0
    assert err.count("\n") == 1 and err.startswith("greedygp: error: "), err
    assert "Traceback" not in err
    assert message in err, err


FIT = ["--n-active", "15", "--n-em-iter", "0", "-q"]


def test_defect5_fit_refuses_to_overwrite_its_training_data(tmp_path, csv_table, capsys):
    path, _, _ = csv_table
    before = path.read_bytes()
    code, _, err = run_cli(["fit", path, "--targets", "t1", "-o", path, *FIT], capsys)
    assert_one_line_error(code, err, "is the training data this command reads")
    assert path.read_bytes() == before


def test_defect5_fit_refuses_to_replace_a_file_that_is_not_a_model(tmp_path, csv_table, capsys):
    path, _, _ = csv_table
    notes = tmp_path / "notes.txt"
    notes.write_text("important")
    code, _, err = run_cli(["fit", path, "--targets", "t1", "-o", notes, *FIT], capsys)
    assert_one_line_error(code, err, "exists and is not a greedygp model file")
    assert notes.read_text() == "important"


def test_defect5_predict_refuses_to_overwrite_the_model_or_its_data(tmp_path, csv_table, capsys):
    path, X, _ = csv_table
    model = tmp_path / "m.ggp"
    assert run_cli(["fit", path, "--targets", "t1,t2", "-o", model, *FIT], capsys)[0] == 0
    before = model.read_bytes()
    code, _, err = run_cli(["predict", model, path, "-o", model], capsys)
    assert_one_line_error(code, err, "is the model this command reads")
    assert model.read_bytes() == before
    other = tmp_path / "other.ggp"
    other.write_bytes(before)
    code, _, err = run_cli(["predict", model, path, "-o", other], capsys)
    assert_one_line_error(code, err, "is a greedygp model file")
    code, _, err = run_cli(["predict", model, path, "-o", path], capsys)
    assert_one_line_error(code, err, "is the input data this command reads")


@pytest.mark.parametrize("command", ["fit", "predict"])
def test_defect5_9_output_in_a_missing_folder_or_a_folder_fails_before_the_work(
    tmp_path, csv_table, capsys, monkeypatch, command
):
    path, _, _ = csv_table
    model = tmp_path / "m.ggp"
    assert run_cli(["fit", path, "--targets", "t1,t2", "-o", model, *FIT], capsys)[0] == 0
    started = []
    monkeypatch.setattr(SparseGPRegressor, "fit", lambda *a, **k: started.append(1))
    monkeypatch.setattr(greedygp.cli, "load", lambda *a, **k: started.append(1))
    for output, message in [
        (tmp_path / "missing" / "out", "does not exist"),
        (tmp_path, "is a folder"),
    ]:
        if command == "fit":
            argv = ["fit", path, "--targets", "t1", "-o", output, *FIT]
        else:
            argv = ["predict", model, path, "-o", output]
        code, _, err = run_cli(argv, capsys)
        assert_one_line_error(code, err, message)
    assert not started


@pytest.mark.parametrize(
    "spec, message",
    [
        ("1:2:3:4", "is not a slice like"),
        ("0:4:0", "is not a slice like"),
        ("a:b", "is not a slice like"),
        ("9", "column 9 out of range"),
        ("nope", "no column named 'nope'"),
        ("4,4", "selects a column more than once"),
        ("0:5", "no input columns are left"),
    ],
)
def test_defect9_bad_column_specifications_are_one_line_errors(
    csv_table, tmp_path, capsys, spec, message
):
    path, _, _ = csv_table
    argv = ["fit", path, "--targets", spec, "-o", tmp_path / "m.ggp", *FIT]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, message)


def test_defect9_negative_slices_parse_as_the_help_says(csv_table, tmp_path, capsys):
    path, _, _ = csv_table
    argv = ["fit", path, "--targets", "-2:", "-o", tmp_path / "m.ggp", *FIT]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    assert "fitted 2 output(s) on 150 samples x 3 inputs" in out
    assert list(greedygp.load(tmp_path / "m.ggp").target_names_) == ["t1", "t2"]


@pytest.mark.parametrize(
    "arrays, key, message",
    [
        ({"X": np.float64(3.0), "Y": np.ones(3)}, "X", "has shape (); a table must be 1-D or 2-D"),
        ({"X": np.ones((2, 2, 2)), "Y": np.ones(2)}, "X", "a table must be 1-D or 2-D"),
        ({"X": np.ones((0, 3)), "Y": np.ones(0)}, "X", "has no data rows"),
        ({"X": np.ones((3, 2)) * 1j, "Y": np.ones(3)}, "X", "is not real numbers"),
        ({"X": np.ones((4, 2)), "Y": np.ones(3)}, "X", "has 4 rows but Y has 3"),
    ],
)
def test_defect9_odd_npz_arrays_are_one_line_errors(tmp_path, capsys, arrays, key, message):
    path = tmp_path / "d.npz"
    np.savez(path, **arrays)
    argv = ["fit", path, "--x-key", key, "--y-key", "Y", "-o", tmp_path / "m.ggp", *FIT]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, message)


def test_defect9_a_full_disk_is_one_line_and_leaves_no_partial_file(
    tmp_path, csv_table, capsys, monkeypatch
):
    path, _, _ = csv_table
    model = tmp_path / "m.ggp"
    assert run_cli(["fit", path, "--targets", "t1,t2", "-o", model, *FIT], capsys)[0] == 0

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    code, _, err = run_cli(["fit", path, "--targets", "t1", "-o", tmp_path / "n.ggp", *FIT], capsys)
    assert_one_line_error(code, err, "No space left on device")
    code, _, err = run_cli(["predict", model, path, "-o", tmp_path / "p.csv"], capsys)
    assert_one_line_error(code, err, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ggp", "train.csv"]


def test_defect9_columns_are_matched_by_name_at_predict(tmp_path, csv_table, capsys):
    path, X, _ = csv_table
    model_path = tmp_path / "m.ggp"
    assert run_cli(["fit", path, "--targets", "t1,t2", "-o", model_path, *FIT], capsys)[0] == 0
    model = greedygp.load(model_path)
    assert list(model.feature_names_in_) == ["a", "b", "c"]
    assert list(model.target_names_) == ["t2", "t1"][::-1]
    # the same columns in another order, plus an extra one
    shuffled = tmp_path / "shuffled.csv"
    np.savetxt(shuffled, np.column_stack([X[:, 2], X[:, 0], 7 * X[:, 0], X[:, 1]]),
               delimiter=",", header="c,a,extra,b", comments="")
    out = tmp_path / "pred.csv"
    assert run_cli(["predict", model_path, shuffled, "--std", "-o", out], capsys)[0] == 0
    assert out.read_text().splitlines()[0] == "t1,t2,t1_std,t2_std"
    pred = np.loadtxt(out, delimiter=",", skiprows=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        mean, std = model.predict(X, return_std=True)
    # (BLAS rounding may differ with the arrays' alignment; wrong columns differ by O(1))
    np.testing.assert_allclose(pred[:, :2], mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pred[:, 2:], std, rtol=1e-10, atol=1e-12)
    # --inputs that name other columns than the model's are refused
    code, _, err = run_cli(["predict", model_path, shuffled, "--inputs", "0,1,3"], capsys)
    assert_one_line_error(code, err, "but the model was fitted on ['a', 'b', 'c']")
    missing = tmp_path / "missing.csv"
    np.savetxt(missing, X[:, :2], delimiter=",", header="a,b", comments="")
    code, _, err = run_cli(["predict", model_path, missing], capsys)
    assert_one_line_error(code, err, "no column named 'c'")


def test_defect9_a_closed_pipe_ends_quietly(tmp_path, csv_table, capsys):
    path, _, _ = csv_table
    model = tmp_path / "m.ggp"
    argv = ["fit", path, "--targets", "t1", "--inputs", "a,b,c", "-o", model, *FIT]
    assert run_cli(argv, capsys)[0] == 0
    big = tmp_path / "big.csv"
    rng = np.random.default_rng(0)
    # enough output (about 3 MB) to overflow any pipe buffer
    np.savetxt(big, rng.normal(size=(150000, 3)), delimiter=",", header="a,b,c", comments="")
    proc = subprocess.Popen(
        [sys.executable, "-m", "greedygp.cli", "predict", str(model), str(big)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.readline()
    proc.stdout.close()  # as `| head -1` does
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert proc.returncode == 141 and err == "", err


def test_defect9_internal_errors_are_one_line_unless_debug(
    tmp_path, csv_table, capsys, monkeypatch
):
    path, _, _ = csv_table

    def broken(*args, **kwargs):
        raise RuntimeError("an unforeseen failure\nover two lines")

    monkeypatch.setattr(SparseGPRegressor, "fit", broken)
    argv = ["fit", path, "--targets", "t1", "-o", tmp_path / "m.ggp", *FIT]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, "internal error: RuntimeError: an unforeseen failure over")
    assert "--debug" in err
    with pytest.raises(RuntimeError):
        run_cli(["--debug", *argv], capsys)
    with pytest.raises(RuntimeError):
        run_cli([*argv, "--debug"], capsys)


@pytest.mark.parametrize("metadata, message", BAD_METADATA[:6])
def test_defect7_info_and_predict_report_bad_metadata_in_one_line(
    tmp_path, csv_table, capsys, metadata, message
):
    path, _, _ = csv_table
    bad = tmp_path / "bad.ggp"
    bad.write_bytes(with_metadata(model_bytes(tmp_path), metadata))
    for argv in (["info", bad], ["predict", bad, path]):
        code, _, err = run_cli(argv, capsys)
        assert_one_line_error(code, err, "metadata")


def test_defect9_saving_into_a_missing_folder_names_the_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="the folder does not exist") as info:
        fitted().save(tmp_path / "missing" / "m.ggp")
    assert info.value.filename == str(tmp_path / "missing")
    with pytest.raises(IsADirectoryError):
        fitted().save(tmp_path)
    assert list(tmp_path.iterdir()) == []
