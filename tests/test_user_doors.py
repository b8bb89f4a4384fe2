"""A demanding user's probes of the public doors, each with the clear error it must give.

Every case here failed before its fix: a silent wrong answer (a complex input's
imaginary part dropped, ``predict_rows`` reshaping rows of the wrong width, an
option the CLI accepted and ignored), a hang (a FIFO given to a C loader), or an
error from deep inside (``IndexError``, ``AttributeError``, a NumPy broadcast
message) instead of one that names the problem.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import greedygp
from greedygp import realtime

needs_c = pytest.mark.skipif(not realtime.is_available(), reason="the C library is not built")


def toy(n: int = 120, d: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-3, 3, size=(n, d))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])]) + 0.05 * rng.normal(size=(n, 2))
    return X, Y


@pytest.fixture(scope="module")
def model_files(tmp_path_factory):
    """A two-output model file (independent) and a shared-kernel one (format version 2)."""
    folder = tmp_path_factory.mktemp("doors")
    X, Y = toy()
    independent = folder / "independent.ggp"
    shared = folder / "shared.ggp"
    greedygp.SparseGPRegressor(n_active=15, n_em_iter=0, random_state=0).fit(X, Y).save(
        independent
    )
    greedygp.SparseGPRegressor(
        n_active=15, n_em_iter=0, multi_output="shared", random_state=0
    ).fit(X, Y).save(shared)
    return independent, shared


# ------------------------------------------------------- the C predictors' inputs
@needs_c
def test_complex_inputs_are_refused_not_truncated_to_their_real_part(model_files):
    from greedygp.realtime_online import RealtimeOnlineModel

    independent, shared = model_files
    x = np.array([0.5, -0.2, 1.0]) + 1j
    rt = realtime.RealtimePredictor.load(independent)
    with pytest.raises(TypeError, match="x must hold real numbers.*complex"):
        rt.predict(x)
    with pytest.raises(TypeError, match="x must hold real numbers"):
        rt.predict_output(0, x)
    with pytest.raises(TypeError, match="X must hold real numbers"):
        rt.predict_batch(np.vstack([x, x]))
    with pytest.raises(TypeError, match="x must hold real numbers"):
        rt.predict(None)
    with realtime.SharedRealtimePredictor(shared) as srt:
        with pytest.raises(TypeError, match="x must hold real numbers"):
            srt.predict(x)
    online = RealtimeOnlineModel.load(independent)
    with pytest.raises(TypeError, match="x must hold real numbers"):
        online.predict(x)
    with pytest.raises(TypeError, match="X must hold real numbers"):
        online.update(np.vstack([x]), np.zeros((1, 2)))
    # integers and float32 are real numbers: converted, as before
    np.testing.assert_array_equal(rt.predict(np.array([1, 0, 2])), rt.predict([1.0, 0.0, 2.0]))


@needs_c
def test_an_output_index_must_be_an_integer(model_files):
    rt = realtime.RealtimePredictor.load(model_files[0])
    x = np.zeros(3)
    for bad in (1.7, "1", True):
        with pytest.raises(TypeError, match="output index must be an integer"):
            rt.predict_output(bad, x)
    with pytest.raises(ValueError, match="out of range for 2 outputs"):
        rt.predict_output(2, x)
    assert rt.predict_output(np.int64(1), x) == rt.predict(x)[1]


@needs_c
def test_the_three_c_bindings_take_the_same_shapes_of_x(model_files):
    from greedygp.realtime_online import RealtimeOnlineModel

    independent, shared = model_files
    x = np.array([0.5, -0.2, 1.0])
    with realtime.SharedRealtimePredictor(shared) as srt:
        expected = srt.predict(x)
        for same in (x[None, :], x[:, None]):  # refused before, unlike the other two
            np.testing.assert_array_equal(srt.predict(same), expected)
        with pytest.raises(ValueError, match="x has 2 values, the model has 3 features"):
            srt.predict(x[:2])
    rt = realtime.RealtimePredictor.load(independent)
    online = RealtimeOnlineModel.load(independent)
    for same in (x[None, :], x[:, None]):
        np.testing.assert_array_equal(rt.predict(same), rt.predict(x))
        np.testing.assert_array_equal(online.predict(same), online.predict(x))


@needs_c
def test_shared_predictor_is_a_context_manager(model_files):
    with realtime.SharedRealtimePredictor(model_files[1]) as srt:
        assert srt.predict(np.zeros(3)).shape == (2,)
    with pytest.raises(ValueError, match="has been closed"):
        srt.predict(np.zeros(3))


@needs_c
@pytest.mark.parametrize(
    "loader",
    [
        "from greedygp.realtime import SharedRealtimePredictor as L; L(sys.argv[1])",
        "from greedygp.realtime_online import RealtimeOnlineModel as L; L.load(sys.argv[1])",
    ],
)
def test_a_fifo_given_to_a_c_loader_is_refused_without_blocking(tmp_path, loader):
    fifo = tmp_path / "pipe.ggp"
    os.mkfifo(fifo)
    code = (
        "import sys\nfrom greedygp.realtime import RealtimeError\n"
        f"try:\n    {loader}\nexcept RealtimeError as exc:\n    print(exc)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, str(fifo)], capture_output=True, text=True, timeout=60
    )
    assert f"{fifo}: not a regular file" in run.stdout, run.stderr


@needs_c
def test_shared_loader_messages_name_the_path_once(tmp_path, model_files):
    with pytest.raises(realtime.RealtimeError, match="is it a directory") as info:
        realtime.SharedRealtimePredictor(tmp_path)
    assert str(info.value).startswith(f"{tmp_path}: not a regular file")
    missing = tmp_path / "absent.ggp"
    with pytest.raises(realtime.RealtimeError) as info:
        realtime.SharedRealtimePredictor(missing)
    assert str(info.value) == f"{missing}: cannot open the model file [GGRT_E_IO]"
    with pytest.raises(realtime.RealtimeError) as info:  # a parser message gets the path too
        realtime.SharedRealtimePredictor(model_files[0])
    assert str(info.value).startswith(f"{model_files[0]}: format version 1 has no shared")


# ------------------------------------------------------------- the C online model
@needs_c
def test_online_rows_of_the_wrong_shape_are_refused(model_files):
    from greedygp.realtime_online import RealtimeOnlineModel

    online = RealtimeOnlineModel.load(model_files[0])
    X, Y = toy(6, seed=1)
    before = online.to_bytes()
    with pytest.raises(ValueError, match=r"X must have shape \(n, 3\)"):
        online.predict_rows(X[:, :2])  # 12 values: once reshaped into 4 rows of 3
    with pytest.raises(ValueError, match=r"the 3 row\(s\) of X, i.e. shape \(3, 2\)"):
        online.update(X[:3], Y[:2])
    with pytest.raises(ValueError, match=r"i.e. shape \(2, 2\), got shape \(2, 2, 1\)"):
        online.update(X[:2], Y[:2, :, None])
    with pytest.raises(ValueError, match=r"shape \(3, 2\), got shape \(2, 3\)"):
        online.update(X[:3], Y[:3].T)  # 6 values: once reshaped, rows scrambled
    with pytest.raises(ValueError, match="X has no rows"):
        online.update(X[:0], Y[:0])
    assert online.to_bytes() == before
    online.update(X[0], Y[0])  # one row as vectors, still
    assert online.predict_rows(X).shape == (6, 2)


@needs_c
def test_online_save_errors_name_the_problem(tmp_path, model_files):
    from greedygp.realtime_online import RealtimeOnlineModel

    online = RealtimeOnlineModel.load(model_files[0])
    with pytest.raises(IsADirectoryError, match="is a directory"):
        online.save(tmp_path)
    with pytest.raises(FileNotFoundError, match="the folder does not exist"):
        online.save(tmp_path / "absent" / "m.ggp")
    online.save(tmp_path / "m.ggp")
    assert (tmp_path / "m.ggp").read_bytes() == online.to_bytes()
    assert os.listdir(tmp_path) == ["m.ggp"]  # no temporary file left behind


@needs_c
def test_online_loader_explains_a_shared_kernel_file(model_files):
    from greedygp.realtime_online import RealtimeOnlineModel

    shared = model_files[1]
    with pytest.raises(realtime.RealtimeError, match="multi_output='shared' model") as info:
        RealtimeOnlineModel.load(shared)
    assert str(info.value).startswith(f"{shared}: unsupported format version 2")
    with pytest.raises(realtime.RealtimeError, match="partial_fit"):
        RealtimeOnlineModel.from_bytes(shared.read_bytes())


# ------------------------------------------------------------------ data loaders
def _split(rng: np.random.Generator, n: int = 20) -> dict[str, np.ndarray]:
    return {
        "X_train": rng.normal(size=(n, 21)),
        "Y_train": rng.normal(size=(n, 7)),
        "X_test": rng.normal(size=(n, 21)),
        "Y_test": rng.normal(size=(n, 7)),
    }


@pytest.mark.parametrize(
    "content, message",
    [
        (b"hello world" * 10, r"cannot read MAT file \(IndexError"),
        (b"MATLAB 5.0" * 20, r"cannot read MAT file \(ValueError: Unknown mat file type"),
        ("half", r"cannot read MAT file \(OSError"),
    ],
)
def test_a_damaged_mat_file_is_a_value_error_naming_it(tmp_path, content, message):
    from scipy.io import savemat

    from greedygp.datasets import load_barrett, load_sarcos

    if content == "half":  # a real file, cut in the middle
        savemat(tmp_path / "whole.mat", _split(np.random.default_rng(0), 2000))
        whole = (tmp_path / "whole.mat").read_bytes()
        content = whole[: len(whole) // 2]
    (tmp_path / "Sarcos_data.mat").write_bytes(content)
    (tmp_path / "Real_Barrett_data.mat").write_bytes(content)
    for load, name in ((load_sarcos, "Sarcos_data.mat"), (load_barrett, "Real_Barrett_data.mat")):
        with pytest.raises(ValueError, match=message) as info:
            load("real", root=tmp_path)
        assert str(info.value).startswith(str(tmp_path / name))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"X_train": np.array(["a", "b"])}, r"X_train is not real numbers \(dtype <U1\)"),
        ({"X_train": np.zeros((0, 21)), "Y_train": np.zeros((0, 7))}, "X_train has no rows"),
        ({"Y_test": np.zeros((0, 7))}, "Y_test has no rows"),
    ],
)
def test_split_arrays_that_are_not_tables_are_named(tmp_path, change, message):
    from scipy.io import savemat

    from greedygp.datasets import load_npz, load_sarcos

    arrays = {**_split(np.random.default_rng(0)), **change}
    savemat(tmp_path / "Sarcos_data.mat", arrays)
    with pytest.raises(ValueError, match=f"Sarcos_data.mat: {message}"):
        load_sarcos("real", root=tmp_path)
    np.savez(tmp_path / "split.npz", **arrays)
    with pytest.raises(ValueError, match=f"split.npz: {message}"):
        load_npz(tmp_path / "split.npz")


def test_npz_and_csv_loaders_name_the_users_file(tmp_path):
    from greedygp.datasets import DatasetNotFoundError, load_csv, load_npz, read_table

    (tmp_path / "zip.npz").write_bytes(b"PK\x03\x04 not really a zip file")
    with pytest.raises(ValueError, match=r"zip.npz: cannot read NPZ file \(File is not a zip"):
        load_npz(tmp_path / "zip.npz")
    np.savez(tmp_path / "objects.npz", X_train=np.array([1, None], dtype=object))
    with pytest.raises(ValueError, match=r"objects.npz: cannot read NPZ file \(Object arrays"):
        load_npz(tmp_path / "objects.npz")
    for call in (lambda p: load_npz(p), lambda p: read_table(p), lambda p: load_csv(p, p)):
        with pytest.raises(DatasetNotFoundError, match="is a folder, not a data file"):
            call(tmp_path)
        with pytest.raises(DatasetNotFoundError) as info:
            call(tmp_path / "absent.csv")
        assert str(info.value) == f"{tmp_path / 'absent.csv'}: no such file"  # no IAS blurb


def test_a_pipe_given_as_a_table_is_named_not_called_missing(tmp_path):
    from greedygp.datasets import DatasetNotFoundError, read_table

    fifo = tmp_path / "rows.csv"
    os.mkfifo(fifo)  # what a shell's <(command) passes; it said "no such file"
    with pytest.raises(DatasetNotFoundError, match="rows.csv: not a regular file"):
        read_table(fifo)


@pytest.mark.parametrize("n_targets", [0, -1, 1.5, True])
def test_load_csv_needs_a_positive_number_of_targets(tmp_path, n_targets):
    from greedygp.datasets import load_csv

    path = tmp_path / "t.csv"
    np.savetxt(path, np.random.default_rng(0).normal(size=(10, 4)), delimiter=",")
    # n_targets=0 once gave X with no columns and Y = the whole table
    with pytest.raises(ValueError, match="n_targets must be a positive integer"):
        load_csv(path, path, n_targets=n_targets)


def test_subsample_train_needs_a_positive_size():
    from greedygp.datasets import Dataset

    rng = np.random.default_rng(0)
    data = Dataset("toy", *(_split(rng)[k] for k in ("X_train", "Y_train", "X_test", "Y_test")))
    for n in (0, -1, 2.5):
        with pytest.raises(ValueError, match="n must be a positive integer"):
            data.subsample_train(n)
    assert data.subsample_train(5).X_train.shape == (5, 21)


def test_nmse_of_non_finite_values_is_an_error_not_nan():
    from greedygp.datasets import nmse

    y = np.array([1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError, match="y_pred has 1 NaN or infinite value.*row 2"):
        nmse(y, np.array([1.0, 2.0, np.nan, 4.0]))
    with pytest.raises(ValueError, match="y_true has 2 NaN"):
        nmse(np.column_stack([y, [np.inf, 1, 2, np.nan]]), np.zeros((4, 2)))
    assert nmse(y, y) == 0.0


# ------------------------------------------------------------------ command line
def run_cli(argv, capsys) -> tuple[int, str, str]:
    from greedygp.cli import main

    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_demo_has_no_criterion_option_it_would_ignore(capsys):
    from greedygp.cli import main

    # demo always compares ME with random; --criterion sb was accepted and ignored
    with pytest.raises(SystemExit) as info:
        main(["demo", "--criterion", "sb"])
    assert info.value.code == 2
    assert "unrecognized arguments: --criterion sb" in capsys.readouterr().err


def test_fit_names_the_first_non_finite_cell(tmp_path, capsys):
    table = np.random.default_rng(0).normal(size=(30, 4))
    table[7, 2] = np.nan
    table[9, 3] = np.inf
    path = tmp_path / "t.csv"
    np.savetxt(path, table, delimiter=",")
    out = tmp_path / "m.ggp"
    code, _, err = run_cli(["fit", path, "--targets", "-1", "-o", out, "-q"], capsys)
    assert code == 2
    assert err == (
        f"greedygp: error: {path}: 1 NaN or infinite input value(s), the first in data row 7 "
        "(counting from 0), column 2\n"
    )
    code, _, err = run_cli(["fit", path, "--targets", "3", "--inputs", "0,1", "-o", out], capsys)
    assert "1 NaN or infinite target value(s), the first in data row 9" in err
    np.savez(tmp_path / "t.npz", X=table[:, :3], Y=table[:, 3])
    code, _, err = run_cli(
        ["fit", tmp_path / "t.npz", "--x-key", "X", "--y-key", "Y", "-o", out], capsys
    )
    assert "input value(s), the first in data row 7 (counting from 0), input column 2" in err
    assert not out.exists()


def _row_sums(X: np.ndarray) -> np.ndarray:
    return X.sum(axis=1)


def test_predict_names_non_finite_inputs_and_a_prior_mean_it_cannot_supply(tmp_path, capsys):
    X, Y = toy(60)
    model_path, data = tmp_path / "m.ggp", tmp_path / "x.csv"
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(X, Y[:, 0]).save(model_path)
    bad = X[:10].copy()
    bad[4, 1] = -np.inf
    np.savetxt(data, bad, delimiter=",")
    code, _, err = run_cli(["predict", model_path, data], capsys)
    assert (code, err) == (2, f"greedygp: error: {data}: 1 NaN or infinite input value(s), "
                              "the first in data row 4 (counting from 0), input column 1\n")
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0, prior_mean=_row_sums).fit(
        X, Y[:, 0] + X.sum(axis=1)
    ).save(model_path)
    np.savetxt(data, X[:10], delimiter=",")
    code, _, err = run_cli(["predict", model_path, data], capsys)
    # it said: pass the same function, greedygp.load(path, prior_mean=f) or set_params
    assert code == 2 and "which the command line cannot supply" in err


def test_fit_on_a_folder_says_so(tmp_path, capsys):
    code, _, err = run_cli(["fit", tmp_path, "--targets", "-1", "-o", tmp_path / "m.ggp"], capsys)
    assert (code, err) == (2, f"greedygp: error: {tmp_path}: is a folder, not a data file\n")


# ------------------------------------------------------------------- baselines
def test_baseline_lengthscale_of_the_wrong_length_is_named():
    from greedygp.baselines import LocalGPRegressor, RandomFourierRLS

    X, Y = toy(40)
    hyp = {"lengthscale": [1.0, 2.0], "signal_var": 1.0, "noise_var": 0.1}
    for cls in (RandomFourierRLS, LocalGPRegressor):  # once a NumPy broadcast error
        with pytest.raises(ValueError, match=r"lengthscale must be a scalar or have 3 entries"):
            cls(**hyp).fit(X, Y[:, 0])


@pytest.mark.parametrize(
    "params, message",
    [
        ({"C": -1.0}, "C must hold numbers > 0, got -1.0"),
        ({"C_grid": (1.0, 0.0)}, "C_grid must hold numbers > 0, got 0.0"),
        ({"nu": 2.0}, r"nu must hold numbers in \(0, 1\], got 2.0"),
        ({"gamma": float("nan")}, "gamma must hold numbers > 0, got nan"),
        ({"gamma_factor_grid": ("a",)}, "gamma_factor_grid must hold numbers > 0, got 'a'"),
    ],
)
def test_nusvr_parameters_are_checked_before_the_grid_search(params, message):
    from greedygp.baselines import NuSVRRegressor

    X, Y = toy(40)
    # C=-1 once surfaced as GridSearchCV's "All the 18 fits failed"
    with pytest.raises(ValueError, match=message):
        NuSVRRegressor(**params).fit(X, Y[:, 0])


def test_baselines_take_a_column_vector_target_like_sklearn():
    from sklearn.exceptions import DataConversionWarning

    from greedygp.baselines import RandomFourierRLS

    X, Y = toy(60)
    model = RandomFourierRLS(n_features=40, lengthscale=1.0, signal_var=1.0, noise_var=0.1,
                             random_state=0)
    flat = model.fit(X, Y[:, 0]).predict(X)
    with pytest.warns(DataConversionWarning):
        column = model.fit(X, Y[:, :1]).predict(X)
    np.testing.assert_array_equal(column, flat)
    with pytest.raises(ValueError, match="fit one model per column"):
        model.fit(X, Y)


# ---------------------------------------------------------------- estimators
def test_likelihood_at_another_theta_after_partial_fit_says_why_not():
    X, Y = toy()
    model = greedygp.SparseGPRegressor(n_active=15, n_em_iter=0, random_state=0).fit(X, Y[:, 0])
    theta = model.theta_
    model.log_marginal_likelihood(theta)  # the fit's rows are kept
    model.partial_fit(X[:5], Y[:5, 0])
    # the message once blamed a model "loaded from a file or joined by stack_outputs"
    with pytest.raises(ValueError, match="updated by partial_fit"):
        model.log_marginal_likelihood(theta)


# --------------------------------------------------------------------- Dask
def _dask_array():
    return pytest.importorskip("dask.array", reason="the dask extra is not installed")


@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("distributed", reason="the dask extra is not installed")
    # threads, not processes: up in well under a second
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster, distributed.Client(cluster) as client:
        yield client


def _distributed_fit(client, X, y, **options):
    from greedygp.criteria import Selector
    from greedygp.distributed import fit_dtc_distributed
    from greedygp.kernels import Hyperparameters

    hyperparameters = Hyperparameters.from_values(np.ones(3), 1.0, 0.1, 3)
    settings = {"n_active": 10, "selector": Selector("me"), "n_em_iter": 0, **options}
    return fit_dtc_distributed(client, X, y, hyperparameters, **settings)


@pytest.mark.parametrize("client", [None, "tcp://127.0.0.1:8786"])
def test_fit_dtc_distributed_needs_a_client(client):
    _dask_array()
    X, Y = toy()
    with pytest.raises(TypeError, match="client must be a dask.distributed Client, got"):
        _distributed_fit(client, X, Y[:, 0])  # once AttributeError: ... 'scheduler_info'


@pytest.mark.parametrize(
    "options, message",
    [
        ({"n_active": 0}, "n_active must be an integer >= 1, got 0"),  # an empty model, once
        ({"n_active": -3}, "n_active must be an integer >= 1, got -3"),
        ({"m_step_iter": 0, "n_em_iter": 1}, "m_step_iter must be an integer >= 1, got 0"),
        ({"batch_size": 2.5}, "batch_size must be an integer >= 1, got 2.5"),
    ],
)
def test_fit_dtc_distributed_checks_its_counts(dask_client, options, message):
    X, Y = toy()
    with pytest.raises(ValueError, match=message):
        _distributed_fit(dask_client, X, Y[:, 0], **options)


def test_fit_dtc_distributed_names_bad_data(dask_client):
    X, Y = toy()
    bad = X.copy()
    bad[117, 1] = np.nan  # once a LinAlgError from the first Cholesky factor
    with pytest.raises(ValueError, match="NaN or infinity in 1 row.*the first at row 117"):
        _distributed_fit(dask_client, bad, Y[:, 0])
    da = _dask_array()
    chunked = da.from_array(bad, chunks=(40, 3))
    with pytest.raises(ValueError, match="the first at row 117"):
        _distributed_fit(dask_client, chunked, da.from_array(Y[:, 0], chunks=40))
    with pytest.raises(ValueError, match="hyperparameters have 3 length scales, but X has 2"):
        _distributed_fit(dask_client, X[:, :2], Y[:, 0])  # once a broadcast error
    with pytest.raises(ValueError, match=r"y \(n,\) with the same n; got \(120, 3\), \(120, 2\)"):
        _distributed_fit(dask_client, X, Y)  # once reported as y of shape (240,)


def test_dask_estimator_doors(dask_client):
    X, Y = toy()
    Xd = _dask_array().from_array(X, chunks=(40, 3))
    model = greedygp.SparseGPRegressor(n_active=10, n_em_iter=0, random_state=0)
    with pytest.raises(ValueError, match=r"X has 120 rows but y has shape \(60,\)"):
        model.fit(Xd, Y[:60, 0])  # once "Chunks do not add up to shape"
    model.fit(Xd, Y[:, 0])
    # at the call, not later inside compute()
    with pytest.raises(ValueError, match="X has 2 features, but SparseGPRegressor is expecting 3"):
        model.predict(Xd[:, :2])
    np.testing.assert_allclose(model.predict(Xd).compute(), model.predict(X), rtol=1e-12)


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda: greedygp.SparseGPRegressor(
                n_active=10, optimize_max_samples=20, m_step_max_samples=50
            ),
            "both 'm_step_max_samples' .* and 'optimize_max_samples' are set",
        ),
        (
            lambda: greedygp.FITCRegressor(n_active=10, n_inducing=5),
            "both 'n_inducing' .* and 'n_active' are set",
        ),
        (
            lambda: greedygp.ExactGPRegressor(chunk_size=100, block_size=50),
            "both 'block_size' .* and 'chunk_size' are set",
        ),
    ],
)
def test_an_old_parameter_name_never_overrides_the_new_one_silently(make, message):
    X, Y = toy(60)
    with pytest.raises(ValueError, match=message):
        make().fit(X, Y[:, 0])


def test_the_renaming_warning_names_this_release():
    X, Y = toy(60)
    model = greedygp.SparseGPRegressor(n_active=5, n_em_iter=1, m_step_max_samples=30)
    # it once said "renamed ... in greedygp 0.2", a release after this one
    with pytest.warns(FutureWarning, match=rf"\(greedygp {greedygp.__version__}\) and will be "
                      "removed in the next release; pass optimize_max_samples=30 instead"):
        model.fit(X, Y[:, 0])
    assert model._param("optimize_max_samples") == 30


# ------------------------------------------------------------------- model files
def _resign(data: bytes) -> bytes:
    import struct
    import zlib

    body = data[:-8]
    return body + struct.pack("<II", zlib.crc32(body) & 0xFFFFFFFF, 0)


def test_a_version_that_disagrees_with_the_shared_flag_is_explained(tmp_path, model_files):
    import struct

    from greedygp.model_file import ModelFileError

    independent, shared = model_files
    v2 = tmp_path / "v2.ggp"  # version 2 without the shared section
    data = independent.read_bytes()
    v2.write_bytes(_resign(data[:8] + struct.pack("<I", 2) + data[12:]))
    # the message was "format version 2 with flags 1"
    with pytest.raises(ModelFileError, match="format version 2 needs the shared-section flag"):
        greedygp.load(v2)
    v1 = tmp_path / "v1.ggp"  # a shared file relabelled version 1
    data = shared.read_bytes()
    v1.write_bytes(_resign(data[:8] + struct.pack("<I", 1) + data[12:]))
    with pytest.raises(ModelFileError, match="format version 1 cannot have the shared-section"):
        greedygp.load(v1)


@needs_c
def test_from_bytes_given_a_path_points_to_load(model_files):
    from pathlib import Path

    from greedygp.realtime_online import RealtimeOnlineModel

    path = model_files[0]
    for loader, name in ((realtime.RealtimePredictor, "RealtimePredictor"),
                         (RealtimeOnlineModel, "RealtimeOnlineModel")):
        # a str once gave "string argument without an encoding"
        for wrong in (str(path), Path(path)):
            with pytest.raises(TypeError, match=rf"got .*; to read a file by its path, call "
                               rf"{name}.load\(path\)"):
                loader.from_bytes(wrong)
        with pytest.raises(TypeError, match="takes the bytes of a model file, got float"):
            loader.from_bytes(1.5)
        assert loader.from_bytes(path.read_bytes()).n_outputs == 2


def test_predict_output_to_a_pipe_is_refused_not_replaced(tmp_path, capsys):
    X, Y = toy(40)
    model_path, data, fifo = tmp_path / "m.ggp", tmp_path / "x.csv", tmp_path / "out.csv"
    greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(X, Y[:, 0]).save(model_path)
    np.savetxt(data, X[:5], delimiter=",")
    os.mkfifo(fifo)
    code, _, err = run_cli(["predict", model_path, data, "-o", fifo], capsys)
    # the atomic write renamed a regular file over the pipe: "wrote 5 predictions"
    assert code == 2 and "not a regular file (a pipe or a device)" in err
    assert not fifo.is_file()


def test_saving_over_a_pipe_leaves_the_pipe(tmp_path):
    import stat

    X, Y = toy(40)
    model = greedygp.SparseGPRegressor(n_active=5, n_em_iter=0).fit(X, Y[:, 0])
    fifo = tmp_path / "m.ggp"
    os.mkfifo(fifo)
    # a pipe, or /dev/null: the atomic rename put a regular file in its place
    with pytest.raises(FileExistsError, match="not a regular file.*refusing to replace it"):
        model.save(fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert os.listdir(tmp_path) == ["m.ggp"]


@needs_c
def test_the_c_online_writer_leaves_a_pipe_or_a_folder_alone(tmp_path, model_files):
    import stat

    from greedygp.realtime_online import RealtimeOnlineModel

    online = RealtimeOnlineModel.load(model_files[0])
    fifo = tmp_path / "out.ggp"
    os.mkfifo(fifo)
    # ggrt_online_save, the C API (Python's save writes to_bytes through write_atomically)
    for target in (fifo, tmp_path):
        rc = online._lib.ggrt_online_save(online._handle, os.fsencode(target))
        assert realtime.STATUS_NAMES[rc] == "GGRT_E_IO"
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)  # it renamed a regular file over it
    assert sorted(os.listdir(tmp_path)) == ["out.ggp"]
    written = tmp_path / "written.ggp"
    assert online._lib.ggrt_online_save(online._handle, os.fsencode(written)) == 0
    assert written.read_bytes() == online.to_bytes()
