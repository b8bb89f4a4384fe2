"""The greedygp command line, driven through ``main(argv)``."""

import json
from pathlib import Path

import numpy as np
import pytest

import greedygp
from greedygp.cli import demo_data, main


@pytest.fixture
def table(tmp_path):
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (200, 3))
    Y = np.column_stack([np.sin(X[:, 0]) + X[:, 1], np.cos(X[:, 2])]) + 0.01 * rng.normal(
        size=(200, 2)
    )
    path = tmp_path / "train.csv"
    np.savetxt(path, np.hstack([X, Y]), delimiter=",", header="a,b,c,t1,t2", comments="")
    return path, X, Y


def test_fit_predict_info_round_trip(tmp_path, table, capsys):
    path, X, Y = table
    model_path = tmp_path / "m.ggp"
    argv = [
        "fit",
        str(path),
        "--targets",
        "t1,t2",
        "-o",
        str(model_path),
        "--n-active",
        "30",
        "--n-em-iter",
        "2",
        "-q",
    ]
    assert main(argv) == 0
    assert "fitted 2 output(s) on 200 samples x 3 inputs" in capsys.readouterr().out
    model = greedygp.load(model_path)
    np.savetxt(tmp_path / "x.csv", X[:10], delimiter=",")
    out = tmp_path / "pred.csv"
    assert main(["predict", str(model_path), str(tmp_path / "x.csv"), "--std", "-o", str(out)]) == 0
    pred = np.loadtxt(out, delimiter=",", skiprows=1)
    mean, std = model.predict(X[:10], return_std=True)
    np.testing.assert_allclose(pred[:, :2], mean, rtol=1e-15)
    np.testing.assert_allclose(pred[:, 2:], std, rtol=1e-15)
    assert main(["info", str(model_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_outputs"] == 2 and info["outputs"][0]["n_active"] == 30
    assert info["params"]["n_em_iter"] == 2
    assert len(info["outputs"][1]["nll_trace"]) >= 3  # first E-step + 2 M-steps
    assert main(["info", str(model_path)]) == 0
    out = capsys.readouterr().out
    assert "output 0 (t1): n_active=30" in out and "inputs: a, b, c" in out


def test_fit_from_npz_and_mat_keys(tmp_path, table):
    from scipy.io import savemat

    _, X, Y = table
    np.savez(tmp_path / "d.npz", X_train=X, Y_train=Y)
    savemat(tmp_path / "d.mat", {"X_train": X, "Y_train": Y})
    for name in ("d.npz", "d.mat"):
        out = tmp_path / f"{name}.ggp"
        argv = [
            "fit",
            str(tmp_path / name),
            "--x-key",
            "X_train",
            "--y-key",
            "Y_train",
            "--targets",
            "0",
            "-o",
            str(out),
            "--n-active",
            "10",
            "--n-em-iter",
            "0",
            "-q",
        ]
        assert main(argv) == 0
        assert greedygp.load(out).predict(X[:3]).shape == (3,)


def test_array_keys_take_inputs_and_are_refused_for_text(tmp_path, table, capsys):
    path, X, Y = table
    fit = ["-q", "--n-active", "10", "--n-em-iter", "0"]
    # --x-key on a CSV was ignored: X and Y were both the whole table, so the target
    # column became an input too
    assert main(["fit", str(path), "--x-key", "X", "--targets", "t1", "-o",
                 str(tmp_path / "x.ggp"), *fit]) == 2
    assert "a text table holds no named arrays (key 'X'" in capsys.readouterr().err
    assert not (tmp_path / "x.ggp").exists()
    # --inputs with --x-key was ignored at fit and at predict (whose error said to use it)
    np.savez(tmp_path / "d.npz", X=np.hstack([X, Y]), Y=Y)
    npz = str(tmp_path / "d.npz")
    assert main(["fit", npz, "--x-key", "X", "--y-key", "Y", "--inputs", "0:3", "--targets",
                 "0", "-o", str(tmp_path / "keys.ggp"), *fit]) == 0
    # one array for both (the GPML layout): split by --targets as a CSV's columns
    assert main(["fit", npz, "--x-key", "X", "--y-key", "X", "--targets", "3", "--inputs",
                 "0:3", "-o", str(tmp_path / "one.ggp"), *fit]) == 0
    assert main(["fit", str(path), "--targets", "t1", "--inputs", "a,b,c", "-o",
                 str(tmp_path / "csv.ggp"), *fit]) == 0
    reference = greedygp.load(tmp_path / "csv.ggp").predict(X[:5])
    for name in ("keys.ggp", "one.ggp"):
        model = greedygp.load(tmp_path / name)
        assert model.n_features_in_ == 3
        np.testing.assert_allclose(model.predict(X[:5]), reference, rtol=1e-12)
    capsys.readouterr()
    # --noisy alone was ignored: means only, no std of either kind
    assert main(["predict", str(tmp_path / "keys.ggp"), npz, "--x-key", "X", "--inputs",
                 "0:3", "--noisy"]) == 2
    assert "--noisy chooses the std columns' kind: give --std too" in capsys.readouterr().err
    assert main(["predict", str(tmp_path / "keys.ggp"), npz, "--x-key", "X", "--inputs",
                 "0:3"]) == 0
    pred = np.loadtxt(capsys.readouterr().out.splitlines(), delimiter=",", skiprows=1)
    np.testing.assert_allclose(pred[:5], reference, rtol=1e-12)
    # the same array for inputs and targets, no --inputs: the targets are not inputs
    assert main(["fit", npz, "--x-key", "X", "--y-key", "X", "--targets", "3:", "-o",
                 str(tmp_path / "rest.ggp"), *fit]) == 0
    assert greedygp.load(tmp_path / "rest.ggp").n_features_in_ == 3


@pytest.mark.parametrize(
    "content, argv_extra, message",
    [
        ("a,b\n1,2\n3,x\n", ["--targets", "b"], "not a numeric CSV table"),
        ("a,b\n1,2\n3,nan\n", ["--targets", "b"], "NaN"),
        ("a,b\n", ["--targets", "b"], "no data rows"),
        ("a,b\n1,2\n3,4\n", ["--targets", "z"], "no column named 'z'"),
        ("a,b\n1,2\n3,4\n", [], "say which columns are targets"),
        (
            "a,b\n1,2\n3,4\n",
            ["--targets", "1", "--criterion", "me", "--inputs", "1"],
            "both an input and a target",
        ),
    ],
)
def test_bad_data_gives_a_clear_error(tmp_path, capsys, content, argv_extra, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    code = main(["fit", str(path), "-o", str(tmp_path / "m.ggp"), "-q", *argv_extra])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m.ggp").exists()


def test_unreadable_model_file_is_reported(tmp_path, capsys):
    bad = tmp_path / "m.ggp"
    bad.write_bytes(b"GREEDYGP" + b"\0" * 10)
    assert main(["info", str(bad)]) == 2
    assert "too short" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "none.ggp")]) == 2
    assert "no such model file" in capsys.readouterr().err


def test_unknown_criterion_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit):
        main(["fit", "x.csv", "-o", "m", "--criterion", "maxerr"])
    assert "invalid choice: 'maxerr'" in capsys.readouterr().err


def test_demo_runs_and_prints_the_table(capsys):
    assert main(["demo", "--n-samples", "300", "--n-active", "20", "--n-em-iter", "1", "-q"]) == 0
    out = capsys.readouterr().out
    assert "NMSE me" in out and "tau2" in out


def test_demo_data_is_deterministic():
    a = demo_data(100, seed=3)
    b = demo_data(100, seed=3)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[0].shape == (100, 6) and a[1].shape == (100, 2)


def test_header_names_win_over_slices_and_repeated_names_are_refused(tmp_path, capsys):
    rng = np.random.default_rng(1)
    data = rng.normal(size=(40, 3))
    path = tmp_path / "odd.csv"
    np.savetxt(path, data, delimiter=",", header="x:1,u,y", comments="")
    argv = ["fit", str(path), "--targets", "y", "--inputs", "x:1", "-o", str(tmp_path / "m.ggp")]
    assert main([*argv, "--n-active", "5", "--n-em-iter", "0", "-q"]) == 0
    assert list(greedygp.load(tmp_path / "m.ggp").feature_names_in_) == ["x:1"]
    np.savetxt(path, data, delimiter=",", header="a,a,y", comments="")
    assert main([*argv[:3], "y", "-o", str(tmp_path / "n.ggp"), "-q"]) == 2
    assert "repeats the column name(s) a" in capsys.readouterr().err
    assert main([*argv[:3], "y", "--inputs", "a", "-o", str(tmp_path / "n.ggp"), "-q"]) == 2
    assert "more than one column named 'a'" in capsys.readouterr().err



@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--n-samples", "0"], "--n-samples: must be at least 2, got 0"),
        (["--n-active", "0"], "--n-active: must be at least 1, got 0"),
        (["--n-active", "many"], "'many' is not an integer"),
    ],
)
def test_demo_sizes_are_refused_by_the_parser(argv, message, capsys):
    # --n-samples 0 printed the header and then failed in scikit-learn's check
    with pytest.raises(SystemExit):
        main(["demo", "-q", *argv])
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


def test_demo_refuses_more_active_points_than_samples(capsys):
    # it was capped silently while the header named the larger n_active
    assert main(["demo", "-q", "--n-samples", "100", "--n-active", "200"]) == 2
    captured = capsys.readouterr()
    assert "--n-active 200 is more than --n-samples 100" in captured.err
    assert captured.out == ""


_QUICK = ["-q", "--n-active", "10", "--n-em-iter", "0"]


@pytest.mark.parametrize("key", ["--x-key", "--y-key"])
def test_a_lone_array_key_is_refused_not_read_as_inputs_and_targets(tmp_path, table, capsys,
                                                                    key):
    # with one array in the file, the missing key meant 'the only array': the whole of it
    # became the inputs and --targets chose the targets from it, so the target was an
    # input too (the model had 3 + 2 inputs and learned y from y)
    _, X, Y = table
    np.savez(tmp_path / "one.npz", A=np.hstack([X, Y]))
    out = tmp_path / "leak.ggp"
    assert main(["fit", str(tmp_path / "one.npz"), key, "A", "--targets", "3:", "-o", str(out),
                 *_QUICK]) == 2
    other = "--y-key" if key == "--x-key" else "--x-key"
    assert f"{key} without {other}: name the array of the" in capsys.readouterr().err
    assert not out.exists()
    # the same key twice is the documented way to split one array
    assert main(["fit", str(tmp_path / "one.npz"), "--x-key", "A", "--y-key", "A", "--targets",
                 "3:", "-o", str(out), *_QUICK]) == 0
    assert greedygp.load(out).n_features_in_ == 3


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--batch-size", "0", "argument --batch-size: must be at least 1, got 0"),
        ("--n-em-iter", "-1", "argument --n-em-iter: must be at least 0, got -1"),
        ("--blas-threads", "0", "argument --blas-threads: must be at least 1, got 0"),
        ("--optimize-max-samples", "0",
         "argument --optimize-max-samples/--m-step-max-samples: must be at least 1, got 0"),
        ("--seed", "-1", "argument --seed: must be at least 0, got -1"),
        ("--seed", str(2**32), f"argument --seed: must be at most {2**32 - 1}, got {2**32}"),
    ],
)
def test_fit_options_out_of_range_are_refused_by_the_parser(tmp_path, capsys, option, value,
                                                            message):
    # they were refused by the estimator, after the data were read, in its own words
    # ("The 'batch_size' parameter of SparseGPRegressor must be an int in the range ...")
    with pytest.raises(SystemExit) as info:
        main(["fit", str(tmp_path / "not-read.csv"), "--targets", "-1", "-o",
              str(tmp_path / "m.ggp"), option, value])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "SparseGPRegressor" not in err


def test_library_warnings_are_one_line(tmp_path, capsys):
    path = tmp_path / "dup.csv"
    path.write_text("a,t\n1,5\n1,5\n1,5\n")  # three copies of one row: one active point
    assert main(["fit", str(path), "--targets", "t", "-o", str(tmp_path / "m.ggp"), "-q"]) == 0
    err = capsys.readouterr().err
    # Python's format named a line of cli.py and echoed its source on a second line
    assert err.startswith("greedygp: warning: only 1 of the 3 training rows (n_active=")
    assert err.count("\n") == 1 and "cli.py" not in err and "model.fit(" not in err


def test_a_failed_write_names_the_output_not_its_temporary_file(tmp_path, table, capsys,
                                                                monkeypatch):
    import errno
    import os

    import greedygp.cli as cli
    import greedygp.model_file as model_file

    path, X, _ = table
    model = tmp_path / "m.ggp"
    assert main(["fit", str(path), "--targets", "t1,t2", "-o", str(model), *_QUICK]) == 0
    np.savetxt(tmp_path / "x.csv", X[:5], delimiter=",")

    def full_disk(target, data):  # as write_atomically's os.open of its temporary file fails
        tmp = Path(target).parent / f".{Path(target).name}.1234-abcd.tmp"
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))

    monkeypatch.setattr(cli, "write_atomically", full_disk)
    monkeypatch.setattr(model_file, "write_atomically", full_disk)
    capsys.readouterr()
    for argv, out in (
        (["predict", str(model), str(tmp_path / "x.csv"), "-o"], tmp_path / "p.csv"),
        (["fit", str(path), "--targets", "t1", *_QUICK, "-o"], tmp_path / "n.ggp"),
    ):
        assert main([*argv, str(out)]) == 1
        err = capsys.readouterr().err
        assert err == f"greedygp: error: -o {out}: cannot write it (No space left on device)\n"
        assert not out.exists()


def test_std_from_a_mean_only_model_names_the_file_before_reading_data(tmp_path, table,
                                                                      capsys):
    path, X, _ = table
    model = tmp_path / "mean.ggp"
    assert main(["fit", str(path), "--targets", "t1", "-o", str(model), "--mean-only",
                 *_QUICK]) == 0
    capsys.readouterr()
    # the library's 'this model was saved without the factors needed for the variance'
    # came after the data were read, and named neither the file nor what to do
    assert main(["predict", str(model), str(tmp_path / "not-read.csv"), "--std"]) == 2
    assert (f"{model}: the model was saved mean-only (greedygp fit --mean-only, or "
            "save(include_variance=False)), without the factors --std needs; leave out --std"
            in capsys.readouterr().err)


def test_fit_and_predict_read_npy_files(tmp_path, table, capsys):
    _, X, Y = table
    np.save(tmp_path / "train.npy", np.hstack([X, Y[:, :1]]))
    np.save(tmp_path / "x.npy", X[:7])
    model = tmp_path / "m.ggp"
    # an .npy was read as text: "cannot read as text ('utf-8' codec can't decode ...)"
    assert main(["fit", str(tmp_path / "train.npy"), "--targets", "-1", "-o", str(model),
                 *_QUICK]) == 0
    capsys.readouterr()
    assert main(["predict", str(model), str(tmp_path / "x.npy")]) == 0
    pred = np.loadtxt(capsys.readouterr().out.splitlines(), delimiter=",", skiprows=1)
    np.testing.assert_allclose(pred, greedygp.load(model).predict(X[:7]), rtol=1e-15)


def test_predict_minds_only_repeats_of_the_models_own_column_names(tmp_path, table, capsys):
    path, X, _ = table
    model = tmp_path / "m.ggp"
    assert main(["fit", str(path), "--targets", "t1,t2", "-o", str(model), *_QUICK]) == 0
    capsys.readouterr()
    data = tmp_path / "x.csv"
    # two 'note' columns beside a, b, c were refused: 'the header repeats a column name'
    zeros = np.zeros(4)
    np.savetxt(data, np.column_stack([zeros, X[:4, 2], X[:4, 0], zeros, X[:4, 1]]),
               delimiter=",", header="note,c,a,note,b", comments="")
    assert main(["predict", str(model), str(data)]) == 0
    pred = np.loadtxt(capsys.readouterr().out.splitlines(), delimiter=",", skiprows=1)
    np.testing.assert_allclose(pred, greedygp.load(model).predict(X[:4]), rtol=1e-10)
    # a repeated name that the model takes is ambiguous, and said to be
    np.savetxt(data, X[:4, [0, 1, 2, 0]], delimiter=",", header="a,b,c,a", comments="")
    assert main(["predict", str(model), str(data)]) == 2
    assert ("the header has more than one column named 'a', an input of the model; choose "
            "the columns by index with --inputs" in capsys.readouterr().err)


def test_predict_on_an_npz_of_several_arrays_names_an_option_it_has(tmp_path, table, capsys):
    path, X, Y = table
    model = tmp_path / "m.ggp"
    assert main(["fit", str(path), "--targets", "t1", "-o", str(model), *_QUICK]) == 0
    np.savez(tmp_path / "d.npz", X=X, Y=Y)
    capsys.readouterr()
    # it said 'choose one with --x-key/--y-key', and predict has no --y-key
    assert main(["predict", str(model), str(tmp_path / "d.npz")]) == 2
    err = capsys.readouterr().err
    assert "holds arrays ['X', 'Y']; choose one with key= (on the command line: --x-key" in err


def test_info_shows_how_the_optimisation_ended_and_tolerates_old_files(tmp_path, table, capsys):
    from greedygp.model_file import read_model, write_model

    path, X, Y = table
    model_path = tmp_path / "m.ggp"
    assert main(["fit", str(path), "--targets", "t1,t2", "-o", str(model_path), "--n-active",
                 "20", "--n-em-iter", "2", "-q"]) == 0
    model = greedygp.load(model_path)
    capsys.readouterr()
    assert main(["info", str(model_path), "--json"]) == 0
    outputs = json.loads(capsys.readouterr().out)["outputs"]
    for j, out in enumerate(outputs):
        assert out["optimizer_status"] == model.optimizer_status_[j]
        assert out["optimizer_message"] == model.optimizer_message_[j]
        assert out["n_optimizer_runs"] == model.n_optimizer_runs_[j] == out["n_iter"] == 2
        assert out["n_accepted_runs"] == model.n_accepted_runs_[j]
        assert out["n_failed_evaluations"] == model.n_failed_evaluations_[j]
    assert main(["info", str(model_path)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "optimiser:" in line]
    assert len(lines) == 2  # one per output
    assert lines[0].strip().startswith(
        f"optimiser: 2 L-BFGS-B runs, {model.n_accepted_runs_[0]} accepted, 0 failed "
        f"evaluations; worst end: stopped at its cap ({model.optimizer_message_[0]})"
    )
    # a file written before the outcome was recorded: said so, null in the JSON
    contents = read_model(model_path)
    for out in contents.metadata["outputs"]:
        for key in ("optimizer_status", "optimizer_message", "n_optimizer_runs",
                    "n_accepted_runs", "n_failed_evaluations"):
            del out[key]
    write_model(tmp_path / "old.ggp", contents)
    assert main(["info", str(tmp_path / "old.ggp")]) == 0
    text = capsys.readouterr().out
    assert text.count("optimiser: not recorded (a file written before") == 2
    assert main(["info", str(tmp_path / "old.ggp"), "--json"]) == 0
    old = json.loads(capsys.readouterr().out)["outputs"]
    assert old[0]["optimizer_status"] is None and old[0]["n_optimizer_runs"] is None
    assert old[0]["n_iter"] == 2
