"""How each estimator's hyperparameter optimisation ended: fitted attributes and warnings.

L-BFGS-B's abnormal ends, failed evaluations and runs that kept their start were
silent; these tests force them (an objective whose gradient points uphill, one that
fails) and check what the estimators report, that the normal caps (DTC's
``m_step_iter``, FITC's ``n_steps``) do not warn, and that the record survives
``save``/``greedygp.load``.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from reference import smooth_problem
from sklearn.exceptions import ConvergenceWarning

import greedygp
import greedygp.em as em_module
import greedygp.estimator as estimator_module
import greedygp.fitc as fitc_module
from greedygp import ExactGPRegressor, FITCRegressor, SparseGPRegressor
from greedygp.model_file import ModelFileContents, ModelFileError, read_model, write_model

OUTCOME = ("optimizer_status_", "n_failed_evaluations_", "n_optimizer_runs_", "n_accepted_runs_")


def uphill(function, gradient_slots):
    """``function`` with the gradients at ``gradient_slots`` of its result negated."""

    def wrong(*args, **kwargs):
        out = list(function(*args, **kwargs))
        for i in gradient_slots:
            out[i] = -np.asarray(out[i])
        return tuple(out)

    return wrong


def test_an_abnormal_fitc_end_warns_at_the_caller_and_is_recorded(monkeypatch):
    # a gradient that points uphill: the line searches fail; SciPy 1.17 reports this run
    # as status 1 (its evaluations had passed n_steps) with the message "ABNORMAL: "
    monkeypatch.setattr(fitc_module, "_nll_and_grad", uphill(fitc_module._nll_and_grad, (1, 2)))
    X, y = smooth_problem(60)
    with pytest.warns(ConvergenceWarning, match="output 0: L-BFGS-B ended abnormally") as record:
        model = FITCRegressor(n_active=6, n_steps=20, random_state=0).fit(X, y)
    assert [w.filename for w in record if w.category is ConvergenceWarning] == [__file__]
    assert model.optimizer_status_.tolist() == [2]
    assert model.optimizer_message_[0].startswith("ABNORMAL")
    assert model.n_optimizer_runs_.tolist() == [1]


def failing_after_the_first(function):
    """``function`` that raises ``LinAlgError`` from its second call on, and its counts."""
    calls = {"n": 0, "failed": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 1:
            calls["failed"] += 1
            raise np.linalg.LinAlgError("not positive definite")
        return function(*args, **kwargs)

    return failing, calls


@pytest.mark.parametrize("which", ["exact", "fitc"])
def test_failed_evaluations_are_counted_and_a_start_kept_by_them_warns(which, monkeypatch):
    # every trial point fails (K not positive definite, say): SciPy reported convergence
    # (FITC: "NORM OF PROJECTED GRADIENT <= PGTOL") and the fit kept its start, silently
    module, name = ((estimator_module, "exact_nll_and_grad") if which == "exact"
                    else (fitc_module, "_nll_and_grad"))
    failing, calls = failing_after_the_first(getattr(module, name))
    monkeypatch.setattr(module, name, failing)
    X, y = smooth_problem(40)
    make = (ExactGPRegressor(n_starts=1, max_iter=10, random_state=0) if which == "exact"
            else FITCRegressor(n_active=6, n_steps=20, random_state=0))
    with pytest.warns(ConvergenceWarning, match=r"failed evaluations, and no run lowered"):
        model = make.fit(X, y)
    assert calls["failed"] > 0
    assert model.n_failed_evaluations_.tolist() == [calls["failed"]]
    assert model.n_accepted_runs_.tolist() == [0] and model.n_optimizer_runs_.tolist() == [1]


def test_the_normal_caps_do_not_warn():
    # m_step_iter and n_steps are the DTC's and FITC's stopping rules, not failures
    X, y = smooth_problem(80)
    Y = np.column_stack([y, np.cos(X[:, 1])])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        dtc = SparseGPRegressor(n_active=15, n_em_iter=2, m_step_iter=2, random_state=0).fit(X, Y)
        fitc = FITCRegressor(n_active=6, n_steps=3, random_state=0).fit(X, Y)
        none = SparseGPRegressor(n_active=15, n_em_iter=0).fit(X, y)
        shared = SparseGPRegressor(n_active=15, n_em_iter=2, m_step_iter=2,
                                   multi_output="shared", random_state=0).fit(X, Y)
    assert dtc.optimizer_status_.tolist() == [1, 1]  # each M-step stopped at m_step_iter
    assert dtc.n_optimizer_runs_.tolist() == dtc.n_iter_.tolist() == [2, 2]
    assert dtc.optimizer_message_[0].startswith("STOP: TOTAL NO. OF ITERATIONS")
    assert fitc.optimizer_status_.tolist() == [1, 1] and fitc.n_accepted_runs_.tolist() == [1, 1]
    assert none.optimizer_status_.tolist() == [-1] and none.optimizer_message_ == [""]
    assert none.n_optimizer_runs_.tolist() == [0]
    assert shared.n_optimizer_runs_.tolist() == [2, 2]  # the shared M-steps, for each output
    for model in (dtc, fitc, none, shared):
        assert model.n_failed_evaluations_.tolist() == [0] * len(model.predictors_)


def test_the_exact_gp_warns_at_max_iter_as_scikit_learn_does():
    X, y = smooth_problem(40)
    with pytest.warns(ConvergenceWarning, match="stopped at its iteration cap") as record:
        model = ExactGPRegressor(max_iter=2, random_state=0).fit(X, y)
    assert record[0].filename == __file__
    assert "Increase max_iter (now 2)" in str(record[0].message)
    assert model.optimizer_status_.tolist() == [1] and model.n_optimizer_runs_.tolist() == [2]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        converged = ExactGPRegressor(random_state=0).fit(X, y)
        fixed = ExactGPRegressor(optimizer=None).fit(X, y)
    assert converged.optimizer_status_.tolist() == [0]
    assert converged.optimizer_message_[0].startswith("CONVERGENCE")
    assert fixed.optimizer_status_.tolist() == [-1] and fixed.n_optimizer_runs_.tolist() == [0]


def test_the_dtc_warns_only_when_no_m_step_moved(monkeypatch):
    X, y = smooth_problem(80)
    kwargs = dict(n_active=15, n_em_iter=2, m_step_iter=3, random_state=0)
    nll = em_module.negative_log_likelihood
    m_step = em_module.m_step
    state = {"m_steps": 0, "calls": 0, "from": 1}

    def counted_m_step(*args, **kw):
        state["m_steps"] += 1
        state["calls"] = 0
        return m_step(*args, **kw)

    def failing_from_the_second_call(*args, **kw):
        # an M-step from "from" on: only its start evaluates, every trial point fails
        state["calls"] += 1
        if state["m_steps"] >= state["from"] and state["calls"] > 1:
            raise np.linalg.LinAlgError("not positive definite")
        return nll(*args, **kw)

    monkeypatch.setattr(em_module, "m_step", counted_m_step)
    monkeypatch.setattr(em_module, "negative_log_likelihood", failing_from_the_second_call)
    # no M-step moves: the initial hyperparameters stay, which warns
    with pytest.warns(ConvergenceWarning, match="the start was kept") as record:
        stuck = SparseGPRegressor(**kwargs).fit(X, y)
    assert record[0].filename == __file__
    assert stuck.n_accepted_runs_.tolist() == [0] and stuck.n_failed_evaluations_[0] > 0
    # the first M-step moves, the second fails to: recorded, not warned about
    state.update(m_steps=0, **{"from": 2})
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        moved = SparseGPRegressor(**kwargs).fit(X, y)
    assert moved.n_accepted_runs_.tolist() == [1] and moved.n_failed_evaluations_[0] > 0
    assert moved.n_optimizer_runs_.tolist() == [2]


@pytest.mark.parametrize(
    "make",
    [
        lambda: SparseGPRegressor(n_active=12, n_em_iter=2, m_step_iter=2, random_state=0),
        lambda: FITCRegressor(n_active=5, n_steps=3, random_state=0),
        lambda: ExactGPRegressor(max_iter=2, random_state=0),
    ],
)
def test_the_record_survives_save_and_load_and_old_files_load(make, tmp_path):
    X, y = smooth_problem(50)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # the exact GP's max_iter=2
        model = make().fit(X, np.column_stack([y, -y]))
    model.save(tmp_path / "m.ggp")
    back = greedygp.load(tmp_path / "m.ggp")
    assert back.optimizer_message_ == model.optimizer_message_
    for name in OUTCOME:
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.n_optimizer_runs_.min() > 0
    # a file written before the record was kept: no run known, as for n_iter_
    contents = read_model(tmp_path / "m.ggp")
    keys = ("optimizer_status", "optimizer_message", "n_failed_evaluations",
            "n_optimizer_runs", "n_accepted_runs")
    for out in contents.metadata["outputs"]:
        for key in keys:
            del out[key]
    write_model(tmp_path / "old.ggp", contents)
    old = greedygp.load(tmp_path / "old.ggp")
    assert old.optimizer_status_.tolist() == [-1, -1] and old.optimizer_message_ == ["", ""]
    assert old.n_optimizer_runs_.tolist() == old.n_failed_evaluations_.tolist() == [0, 0]
    np.testing.assert_array_equal(old.predict(X[:3]), model.predict(X[:3]))
    # a value of the wrong type is named
    contents.metadata["outputs"][1]["optimizer_status"] = "2"
    with pytest.raises(ModelFileError, match=r"outputs\[1\].optimizer_status"):
        write_model(tmp_path / "bad.ggp", ModelFileContents(
            contents.x_mean, contents.x_scale, contents.outputs, contents.metadata))


@pytest.mark.parametrize("value", ["3", -1, 2.5, [3]])
def test_a_malformed_n_iter_is_a_model_file_error(tmp_path, value):
    # it was not checked: load raised a bare ValueError/TypeError from int(...)
    X, y = smooth_problem(30)
    FITCRegressor(n_active=4, n_steps=2, random_state=0).fit(X, y).save(tmp_path / "m.ggp")
    contents = read_model(tmp_path / "m.ggp")
    contents.metadata["outputs"][0]["n_iter"] = value
    with pytest.raises(ModelFileError, match=r"outputs\[0\].n_iter"):
        write_model(tmp_path / "bad.ggp", ModelFileContents(
            contents.x_mean, contents.x_scale, contents.outputs, contents.metadata))


def test_online_m_steps_add_to_the_record_and_n_iter(monkeypatch, tmp_path):
    import greedygp.online as online_module

    X, y = smooth_problem(80)
    model = SparseGPRegressor(n_active=12, n_em_iter=2, m_step_iter=2, buffer_size=200,
                              random_state=0).fit(X, np.column_stack([y, -y]))
    fit = {name: getattr(model, name).copy() for name in (*OUTCOME, "n_iter_")}
    assert fit["n_optimizer_runs_"].tolist() == fit["n_iter_"].tolist() == [2, 2]
    model.partial_fit(X[:10] + 0.1, np.column_stack([y[:10], -y[:10]]))
    accepted = model.online_m_step(max_iter=2)
    assert model.n_iter_.tolist() == model.n_optimizer_runs_.tolist() == [3, 3]
    assert model.n_accepted_runs_.tolist() == (fit["n_accepted_runs_"] + accepted).tolist()
    assert model.optimizer_status_.tolist() == [1, 1]  # its max_iter cap, as the fit's
    # a run whose trial points all fail: counted, its status the highest, not hidden later
    nll = online_module.negative_log_likelihood
    starts = {tuple(out.hyperparameters.to_vector()) for out in model.predictors_}
    calls = {"failed": 0}

    def failing(theta, *args, **kwargs):
        if tuple(theta) not in starts:  # each output's start evaluates, its trial points fail
            calls["failed"] += 1
            raise np.linalg.LinAlgError("not positive definite")
        return nll(theta, *args, **kwargs)

    monkeypatch.setattr(online_module, "negative_log_likelihood", failing)
    model.set_params(buffer_size=200)
    accepted_before = model.n_accepted_runs_.copy()
    assert model.online_m_step(max_iter=3) == [False, False]
    assert calls["failed"] > 0
    assert model.n_failed_evaluations_.sum() == fit["n_failed_evaluations_"].sum() + calls["failed"]
    assert model.n_accepted_runs_.tolist() == accepted_before.tolist()
    assert model.n_iter_.tolist() == model.n_optimizer_runs_.tolist() == [4, 4]
    monkeypatch.setattr(online_module, "negative_log_likelihood",
                        uphill(nll, (1,)))  # the line search fails: an abnormal end
    model.online_m_step(max_iter=5)
    assert model.optimizer_status_[0] == 2
    message = model.optimizer_message_[0]
    assert message.startswith("ABNORMAL")
    monkeypatch.setattr(online_module, "negative_log_likelihood", nll)
    model.online_m_step(max_iter=2)
    assert model.optimizer_status_[0] == 2 and model.optimizer_message_[0] == message
    assert model.n_optimizer_runs_.tolist() == [6, 6]
    # the model file keeps the counts of the fit and of the online M-steps
    model.save(tmp_path / "online.ggp")
    back = greedygp.load(tmp_path / "online.ggp")
    for name in (*OUTCOME, "n_iter_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.optimizer_message_ == model.optimizer_message_


def _without_the_record(path, out_path, outputs=None) -> None:
    """Write ``path`` again as a file from before the optimiser's outcome was kept."""
    contents = read_model(path)
    for j, out in enumerate(contents.metadata["outputs"]):
        if outputs is None or j in outputs:
            for key in ("optimizer_status", "optimizer_message", "n_failed_evaluations",
                        "n_optimizer_runs", "n_accepted_runs"):
                del out[key]
    write_model(out_path, contents)


@pytest.mark.parametrize(
    "make",
    [
        lambda: SparseGPRegressor(n_active=12, n_em_iter=2, m_step_iter=2, random_state=0),
        lambda: SparseGPRegressor(n_active=12, n_em_iter=2, m_step_iter=2, random_state=0,
                                  multi_output="shared"),
        lambda: FITCRegressor(n_active=5, n_steps=3, random_state=0),
        lambda: ExactGPRegressor(max_iter=2, random_state=0),
    ],
)
def test_an_old_file_saved_again_still_says_not_recorded(make, tmp_path, capsys):
    # the re-saved file said status -1 and 0 runs: that the optimiser never ran
    from greedygp.cli import main

    X, y = smooth_problem(50)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # the exact GP's max_iter=2
        model = make().fit(X, np.column_stack([y, -y]))
    model.save(tmp_path / "m.ggp")
    _without_the_record(tmp_path / "m.ggp", tmp_path / "old.ggp")
    old = greedygp.load(tmp_path / "old.ggp")
    old.save(tmp_path / "resaved.ggp")
    for out in read_model(tmp_path / "resaved.ggp").metadata["outputs"]:
        for key in ("optimizer_status", "optimizer_message", "n_failed_evaluations",
                    "n_optimizer_runs", "n_accepted_runs"):
            assert out[key] is None, key  # not recorded, not "no run"
        assert out["n_iter"] == 2 or isinstance(model, FITCRegressor | ExactGPRegressor)
    capsys.readouterr()
    assert main(["info", str(tmp_path / "resaved.ggp")]) == 0
    assert capsys.readouterr().out.count("optimiser: not recorded (a file written before") == 2
    # and through any number of load/save round trips
    greedygp.load(tmp_path / "resaved.ggp").save(tmp_path / "twice.ggp")
    assert main(["info", str(tmp_path / "twice.ggp"), "--json"]) == 0
    outputs = json.loads(capsys.readouterr().out)["outputs"]
    assert [o["optimizer_status"] for o in outputs] == [None, None]
    assert [o["n_optimizer_runs"] for o in outputs] == [None, None]
    # a refit records the outcome again
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        old.fit(X, np.column_stack([y, -y]))
    old.save(tmp_path / "refit.ggp")
    refit = read_model(tmp_path / "refit.ggp").metadata["outputs"]
    assert [o["n_optimizer_runs"] for o in refit] == model.n_optimizer_runs_.tolist()


def test_not_recorded_is_kept_per_output_when_stacked_and_after_online_m_steps(tmp_path):
    X, y = smooth_problem(60)
    make = lambda: SparseGPRegressor(n_active=10, n_em_iter=2, m_step_iter=2,  # noqa: E731
                                     buffer_size=100, random_state=0)
    make().fit(X, y).save(tmp_path / "a.ggp")
    _without_the_record(tmp_path / "a.ggp", tmp_path / "old.ggp")
    fresh = make().fit(X, -y)
    both = greedygp.stack_outputs([greedygp.load(tmp_path / "old.ggp"), fresh])
    both.save(tmp_path / "both.ggp")
    outputs = read_model(tmp_path / "both.ggp").metadata["outputs"]
    assert outputs[0]["n_optimizer_runs"] is None and outputs[0]["optimizer_status"] is None
    assert outputs[1]["n_optimizer_runs"] == fresh.n_optimizer_runs_[0] == 2
    # an online M-step on a model whose fit was not recorded: the attributes count the
    # online runs, but the file cannot say how many the fit made: still not recorded
    old = greedygp.load(tmp_path / "old.ggp")
    old.partial_fit(X[:20], y[:20])
    old.online_m_step(max_iter=2)
    assert old.n_optimizer_runs_.tolist() == [1]
    old.save(tmp_path / "online.ggp")
    assert read_model(tmp_path / "online.ggp").metadata["outputs"][0]["n_optimizer_runs"] is None
