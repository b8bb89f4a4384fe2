"""Checkpointed fits: an interrupted and resumed fit equals an uninterrupted one, bit for bit.

Interruptions are simulated by making the evaluation log raise right after its
k-th append (as a kill right after a record reached the disk would leave it), or,
for a kill in the middle of a write, by cutting the last record short.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from greedygp import FITCRegressor, SparseGPRegressor
from greedygp._optimize import (
    Evaluation,
    MemoryEvaluationLog,
    argument_digest,
    logged_evaluation,
)
from greedygp.checkpoint import CheckpointBusyError, CheckpointError, FileEvaluationLog
from greedygp.criteria import Selector
from greedygp.em import fit_dtc
from greedygp.kernels import Hyperparameters


class Interrupted(Exception):
    """Stands in for the kill of a session."""


def problem(n=300, d=3, seed=0, k=1):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    Y = np.column_stack(
        [np.sin(2 * X[:, 0] + j) * np.cos(X[:, 1]) + 0.1 * rng.standard_normal(n) for j in range(k)]
    )
    return X, (Y[:, 0] if k == 1 else Y)


@pytest.fixture
def interrupt_after(monkeypatch):
    """``interrupt_after(k)``: every FileEvaluationLog raises Interrupted after its k-th append."""

    original = FileEvaluationLog.append

    def arm(k: int) -> None:
        def append(self, digest, evaluation):
            original(self, digest, evaluation)
            if self.evaluated >= k:
                raise Interrupted(f"after {k} evaluations")

        monkeypatch.setattr(FileEvaluationLog, "append", append)

    yield arm
    monkeypatch.undo()


def assert_same_dtc(a, b, X):
    for ha, hb in zip(a.hyperparameters_, b.hyperparameters_, strict=True):
        for key in ("lengthscale", "signal_var", "noise_var"):
            assert np.array_equal(ha[key], hb[key]), key
    for sa, sb in zip(a.active_set_, b.active_set_, strict=True):
        assert np.array_equal(sa, sb)
    assert a.nll_trace_ == b.nll_trace_
    ma, sa_ = a.predict(X, return_std=True)
    mb, sb_ = b.predict(X, return_std=True)
    assert np.array_equal(ma, mb) and np.array_equal(sa_, sb_)


def resume_after(estimator_factory, X, y, directory, k, interrupt_after):
    """Fit into ``directory``, interrupted after ``k`` logged evaluations, then resume."""
    interrupt_after(k)
    with pytest.raises(Interrupted):
        estimator_factory(checkpoint=directory).fit(X, y)
    interrupt_after(10**9)
    return estimator_factory(checkpoint=directory).fit(X, y)


@pytest.mark.parametrize(
    "batch_size, criterion, k, schedule",
    [(1, "me", 4, "incremental"), (1, "me", 13, "incremental"), (8, "random", 7, "incremental"),
     (8, "me", 1, "incremental"), (1, "random", 6, "restart")],
)
def test_interrupted_dtc_fit_resumes_bitwise(
    tmp_path, interrupt_after, batch_size, criterion, k, schedule
):
    X, y = problem()

    def make(**extra):
        return SparseGPRegressor(
            n_active=30, n_em_iter=3, batch_size=batch_size, criterion=criterion,
            em_schedule=schedule, random_state=0, blas_threads=1, **extra,
        )

    plain = make().fit(X, y)
    logged = make(checkpoint=tmp_path / "whole").fit(X, y)
    assert_same_dtc(plain, logged, X)  # logging alone changes nothing
    total = logged.checkpoint_stats_[0]["evaluated"]
    assert total > k
    resumed = resume_after(make, X, y, tmp_path / "cut", k, interrupt_after)
    assert_same_dtc(plain, resumed, X)
    stats = resumed.checkpoint_stats_[0]
    # only the missing evaluations were computed
    assert (stats["replayed"], stats["evaluated"], stats["dropped"]) == (k, total - k, 0)


def test_resume_with_random_state_none_reuses_the_stored_seed(tmp_path, interrupt_after):
    X, y = problem()

    def make(**extra):
        return SparseGPRegressor(n_active=30, n_em_iter=3, criterion="random", blas_threads=1,
                                 **extra)

    resumed = resume_after(make, X, y, tmp_path / "cut", 5, interrupt_after)
    assert resumed.checkpoint_stats_[0]["replayed"] == 5
    # an uninterrupted fit from the same stored seed
    (tmp_path / "whole").mkdir()
    fit_json = (tmp_path / "cut" / "fit.json").read_text()
    assert isinstance(json.loads(fit_json)["seed"], int)
    (tmp_path / "whole" / "fit.json").write_text(fit_json)
    whole = make(checkpoint=tmp_path / "whole").fit(X, y)
    assert whole.checkpoint_stats_[0]["replayed"] == 0
    assert_same_dtc(whole, resumed, X)
    # and a fit without the stored seed draws another one
    other = make(checkpoint=tmp_path / "other").fit(X, y)
    assert not np.array_equal(other.active_set_[0], whole.active_set_[0])


def test_dtc_engine_resumes_from_an_in_memory_log():
    """The pure layer alone: fit_dtc with a MemoryEvaluationLog that stops after k appends."""
    X, y = problem(n=200)

    class StopAfter(MemoryEvaluationLog):
        limit = 5

        def append(self, digest, evaluation):
            super().append(digest, evaluation)
            if self.evaluated >= self.limit:
                raise Interrupted

    def fit(log):
        hyp = Hyperparameters.from_values(np.full(3, 1.7), 1.0, 0.5, 3)
        rng = np.random.default_rng(3)
        return fit_dtc(X, y, hyp, n_active=25, selector=Selector("me", rng=rng), n_em_iter=3,
                       rng=rng, evaluation_log=log)

    whole = fit(None)
    log = StopAfter()
    with pytest.raises(Interrupted):
        fit(log)
    log.rewind()
    log.limit = 10**9
    evaluated_before = log.evaluated
    resumed = fit(log)
    assert np.array_equal(resumed.hyperparameters.to_vector(), whole.hyperparameters.to_vector())
    assert np.array_equal(resumed.state.active_set, whole.state.active_set)
    assert resumed.nll_trace == whole.nll_trace
    assert log.replayed == 5 and log.evaluated - evaluated_before == len(log.records) - 5


def test_a_failed_evaluation_is_replayed_as_a_failure():
    """A LinAlgError is logged as such and raised again on replay, without recomputing."""
    calls = []

    def compute_fails():
        calls.append(1)
        raise np.linalg.LinAlgError("not positive definite")

    def compute_ok():
        calls.append(1)
        return Evaluation(2.0, np.ones(3))

    log = MemoryEvaluationLog()
    digests = [argument_digest(np.full(3, float(i)), b"ctx") for i in range(2)]
    with pytest.raises(np.linalg.LinAlgError):
        logged_evaluation(log, digests[0], compute_fails)
    assert logged_evaluation(log, digests[1], compute_ok).value == 2.0
    log.rewind()
    with pytest.raises(np.linalg.LinAlgError):
        logged_evaluation(log, digests[0], compute_fails)
    again = logged_evaluation(log, digests[1], compute_ok)
    assert calls == [1, 1] and log.replayed == 2
    assert again.value == 2.0 and np.array_equal(again.gradient, np.ones(3))
    again.gradient[:] = 5.0  # the caller's copy: the log keeps its own
    assert np.array_equal(log.records[1][1].gradient, np.ones(3))
    # the context is part of the key
    assert argument_digest(np.zeros(3), b"a") != argument_digest(np.zeros(3), b"b")


def fitc_problem():
    """A fit whose float32 NLL gives way to float64 at evaluation 6 (K_mm's pivots shrink
    as the length scale grows from a short start)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (300, 1))
    return X, np.sin(X[:, 0]) + 0.01 * rng.standard_normal(300)


def make_fitc(**extra):
    kwargs = dict(n_active=12, n_steps=30, lengthscale=0.2, dtype="float32", random_state=0,
                  blas_threads=1)
    return FITCRegressor(**{**kwargs, **extra})


def interrupt_fitc(directory, k, interrupt_after, X, y):
    """A float64 ``make_fitc`` fit into ``directory``, interrupted after ``k`` logged
    evaluations; the log's later appends no longer interrupt."""
    interrupt_after(k)
    with pytest.raises(Interrupted):
        make_fitc(dtype="float64", checkpoint=directory).fit(X, y)
    interrupt_after(10**9)


@pytest.mark.parametrize("k", [3, 12])
def test_interrupted_float32_fitc_fit_resumes_bitwise(tmp_path, interrupt_after, k):
    """Interrupted before (k = 3) and after (k = 12) the switch to float64 at evaluation 6."""
    X, y = fitc_problem()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        plain = make_fitc().fit(X, y)
        resumed = resume_after(make_fitc, X, y, tmp_path, k, interrupt_after)
    switched = [str(w.message) for w in caught if "from evaluation 6 on ran in float64" in
                str(w.message)]
    # the uninterrupted fit, the interrupted one (k = 12) and the resumed one switch at 6
    assert len(switched) == (2 if k < 6 else 3), [str(w.message) for w in caught]
    assert resumed.nll_trace_ == plain.nll_trace_
    pa, pr = plain.predictors_[0], resumed.predictors_[0]
    assert np.array_equal(pa.active_inputs, pr.active_inputs)
    assert plain.hyperparameters_[0]["lengthscale"] == resumed.hyperparameters_[0]["lengthscale"]
    assert np.array_equal(plain.predict(X, return_std=True), resumed.predict(X, return_std=True))
    total = len(plain.nll_trace_[0])
    stats = resumed.checkpoint_stats_[0]
    assert (stats["replayed"], stats["evaluated"]) == (k, total - k)


def test_fitc_pseudo_input_gradient_is_kept(tmp_path):
    """A record holds the whole gradient, m d + d + 2 floats (the docstring's disk cost)."""
    X, y = fitc_problem()
    model = make_fitc(checkpoint=tmp_path, dtype="float64").fit(X, y)
    log = tmp_path / "output_0.log"
    n_records = model.checkpoint_stats_[0]["evaluated"]
    header = log.read_bytes()
    header_size = 20 + int.from_bytes(header[8:16], "little")
    per_record = (log.stat().st_size - header_size) / n_records
    assert per_record == 8 * (12 * 1 + 1 + 2) + 99


def test_half_written_last_record_is_dropped(tmp_path, interrupt_after):
    X, y = problem()

    def make(**extra):
        return SparseGPRegressor(n_active=30, n_em_iter=3, random_state=0, blas_threads=1,
                                 **extra)

    plain = make().fit(X, y)
    interrupt_after(6)
    with pytest.raises(Interrupted):
        make(checkpoint=tmp_path).fit(X, y)
    log = tmp_path / "output_0.log"
    size = log.stat().st_size
    with open(log, "r+b") as f:  # a kill in the middle of the 6th record's write
        f.truncate(size - 40)
    interrupt_after(10**9)
    resumed = make(checkpoint=tmp_path).fit(X, y)
    assert_same_dtc(plain, resumed, X)
    stats = resumed.checkpoint_stats_[0]
    assert (stats["replayed"], stats["dropped"]) == (5, 1)


def fingerprint():
    return {"test": 1}


def write_log(path, n=3, p=4):
    with FileEvaluationLog(path, fingerprint()) as log:
        for i in range(n):
            log.append(argument_digest(np.full(p, float(i))),
                       Evaluation(float(i), np.arange(p, dtype=float) + i, state={"work": "x"}))


def test_log_round_trip_and_cut_short_tail(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size - 3)
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 2 and log.dropped == 1
        for i in range(2):
            got = log.next(argument_digest(np.full(4, float(i))))
            assert got is not None and got.value == i and got.state == {"work": "x"}
            assert np.array_equal(got.gradient, np.arange(4.0) + i)
        assert log.next(argument_digest(np.full(4, 2.0))) is None
        log.append(argument_digest(np.full(4, 2.0)), Evaluation(2.0, np.zeros(4)))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 3 and log.dropped == 0


def test_zero_filled_tail_is_dropped(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    with open(path, "ab") as f:
        f.write(bytes(500))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 3 and log.dropped == 1


def test_another_path_drops_the_stale_records(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    with FileEvaluationLog(path, fingerprint()) as log:
        assert log.next(argument_digest(np.full(4, 0.0))) is not None
        # the argument of evaluation 1 differs: it and evaluation 2 are stale
        assert log.next(argument_digest(np.full(4, 1.5))) is None
        assert log.dropped == 2 and len(log) == 1
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 1


def test_corrupted_digest_is_detected(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    data = bytearray(path.read_bytes())
    header_size = 20 + int.from_bytes(data[8:16], "little")
    record_size = (len(data) - header_size) // 3
    digest_offset = header_size + record_size + 16 + 8  # record 1: header, then its index
    data[digest_offset] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum of record 1 .* fails.*corrupted"):
        FileEvaluationLog(path, fingerprint())


@pytest.mark.parametrize("where", ["header", "record 0", "record 1"])
@pytest.mark.parametrize("byte", [0, 4, 7])
def test_corrupted_length_field_is_detected_not_truncated(tmp_path, where, byte):
    # a length reaching past the file's end looked like a record cut short by a kill:
    # the log was truncated there (the header's: emptied), or the read ran out of memory
    path = tmp_path / "a.log"
    write_log(path)
    data = bytearray(path.read_bytes())
    header_size = 20 + int.from_bytes(data[8:16], "little")
    record_size = (len(data) - header_size) // 3
    offset = {"header": 8, "record 0": header_size + 8,
              "record 1": header_size + record_size + 8}[where]
    data[offset + byte] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="(length|checksum) .*corrupted: remove"):
        FileEvaluationLog(path, fingerprint())
    assert path.read_bytes() == bytes(data)


def test_log_for_another_fit_is_refused(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    with pytest.raises(CheckpointError, match="written for another fit .*test"):
        FileEvaluationLog(path, {"test": 2})
    (tmp_path / "b.log").write_bytes(b"something else entirely")
    with pytest.raises(CheckpointError, match="not a greedygp evaluation log"):
        FileEvaluationLog(tmp_path / "b.log", fingerprint())


def test_a_log_open_in_another_fit_is_refused(tmp_path):
    path = tmp_path / "a.log"
    write_log(path)
    with FileEvaluationLog(path, fingerprint()):
        with pytest.raises(CheckpointBusyError, match="open in another fit"):
            FileEvaluationLog(path, fingerprint())
    with FileEvaluationLog(path, fingerprint()) as log:  # free again once closed
        assert len(log) == 3


def test_estimator_refuses_other_data_and_parameters(tmp_path):
    X, y = problem()
    kwargs = dict(n_active=20, n_em_iter=1, random_state=0, checkpoint=tmp_path)
    SparseGPRegressor(**kwargs).fit(X, y)
    with pytest.raises(CheckpointError, match="another fit \\(training Y\\)"):
        SparseGPRegressor(**kwargs).fit(X, problem(seed=1)[1])
    with pytest.raises(CheckpointError, match="parameter n_active"):
        SparseGPRegressor(**dict(kwargs, n_active=21)).fit(X, y)
    with pytest.raises(CheckpointError, match="random_state 0 != 1"):
        SparseGPRegressor(**dict(kwargs, random_state=1)).fit(X, y)
    with pytest.raises(CheckpointError, match="estimator 'SparseGPRegressor' != 'FITCRegressor'"):
        FITCRegressor(n_active=5, n_steps=2, random_state=0, checkpoint=tmp_path).fit(X, y)
    # what does not change the model may change
    SparseGPRegressor(**kwargs, n_jobs=2, verbose=False, blas_threads=1).fit(X, y)


@pytest.mark.parametrize("content", ["", "{bad", "[]", "1", "null"])
def test_an_unreadable_fit_json_is_refused(tmp_path, content):
    X, y = problem(n=60)
    kwargs = dict(n_active=5, n_em_iter=1, random_state=0, checkpoint=tmp_path)
    SparseGPRegressor(**kwargs).fit(X, y)
    (tmp_path / "fit.json").write_text(content)  # valid JSON but no object: AttributeError
    with pytest.raises(CheckpointError, match="fit.json: unreadable .*remove it"):
        SparseGPRegressor(**kwargs).fit(X, y)


def test_a_log_written_by_other_code_is_refused(tmp_path, monkeypatch):
    # the version string stays the same between commits; the sources' digest does not
    import greedygp.checkpoint as checkpoint_module

    X, y = problem()
    kwargs = dict(n_active=20, n_em_iter=1, random_state=0, checkpoint=tmp_path)
    SparseGPRegressor(**kwargs).fit(X, y)
    monkeypatch.setattr(checkpoint_module, "_source_digest", lambda: "0" * 64)
    with pytest.raises(CheckpointError, match="another fit \\(code '"):
        SparseGPRegressor(**kwargs).fit(X, y)


def test_bad_checkpoint_arguments(tmp_path, monkeypatch):
    X, y = problem(n=50)
    with pytest.raises(ValueError, match="'checkpoint' parameter"):
        SparseGPRegressor(checkpoint=3).fit(X, y)
    with pytest.raises(ValueError, match="multi_output='shared'"):
        SparseGPRegressor(multi_output="shared", checkpoint=tmp_path).fit(X, y)
    with pytest.raises(CheckpointError, match="parameter lengthscale=<object object at"):
        SparseGPRegressor(n_active=5, lengthscale=object(), checkpoint=tmp_path).fit(X, y)
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(CheckpointError, match="is not a directory"):
        SparseGPRegressor(n_active=5, checkpoint=afile).fit(X, y)
    # "" is Path("."): the logs were written into the working directory
    monkeypatch.chdir(tmp_path)
    for estimator in (SparseGPRegressor(n_active=5), FITCRegressor(n_active=5)):
        with pytest.raises(CheckpointError, match="names no directory; use None"):
            estimator.set_params(checkpoint="").fit(X, y)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("estimator", ["dtc", "fitc"])
def test_two_jobs_with_checkpoint_equal_one_job(tmp_path, estimator):
    X, Y = problem(n=250, k=2)
    if estimator == "dtc":
        def make(**extra):
            return SparseGPRegressor(n_active=25, n_em_iter=2, random_state=0, blas_threads=1,
                                     **extra)
    else:
        def make(**extra):
            return FITCRegressor(n_active=8, n_steps=10, random_state=0, blas_threads=1,
                                 **extra)
    one = make(n_jobs=1).fit(X, Y)
    two = make(n_jobs=2, checkpoint=tmp_path).fit(X, Y)
    assert sorted(p.name for p in Path(tmp_path).iterdir()) == [
        "fit.json", "output_0.log", "output_1.log"
    ]
    assert np.array_equal(one.predict(X), two.predict(X))
    assert one.nll_trace_ == two.nll_trace_
    again = make(n_jobs=1, checkpoint=tmp_path).fit(X, Y)  # replays both outputs' logs
    assert [s["evaluated"] for s in again.checkpoint_stats_] == [0, 0]
    assert [s["replayed"] for s in again.checkpoint_stats_] == [
        s["evaluated"] for s in two.checkpoint_stats_
    ]
    assert np.array_equal(one.predict(X), again.predict(X))


class Killed(BaseException):
    """A kill: not an ``Exception``, so the benchmarks do not record it as a failed row."""


@pytest.mark.data
@pytest.mark.parametrize("method", ["dtc-me", "fitc"])
def test_paper_fig3_tiny_interrupted_and_resumed_writes_the_same_row(
    tmp_path, monkeypatch, method
):
    from test_experiments import _load, _rows

    from greedygp.datasets import DATA_ENV, data_root

    if not (data_root() / "Sarcos_data.mat").is_file():
        pytest.skip(f"IAS SARCOS data not found in {data_root()} (set ${DATA_ENV})")
    fig3 = _load("paper_fig3")
    args = ["--tiny", "--methods", method]
    whole = _rows(fig3.main([*args, "--out", str(tmp_path / "whole")]) / "fig3.csv")

    original = FileEvaluationLog.append

    def append(self, digest, evaluation):
        original(self, digest, evaluation)
        if self.evaluated >= 3:
            raise Killed

    monkeypatch.setattr(FileEvaluationLog, "append", append)
    with pytest.raises(Killed):
        fig3.main([*args, "--out", str(tmp_path / "cut")])
    checkpoints = tmp_path / "cut" / "checkpoints"
    assert len(list(checkpoints.iterdir())) == 1  # the interrupted fit's log is kept
    monkeypatch.setattr(FileEvaluationLog, "append", original)
    out = fig3.main([*args, "--resume", "--out", str(tmp_path / "cut")])
    resumed = _rows(out / "fig3.csv")
    columns = ["dataset", "dof", "method", "m", "seed", "nmse", "nmse_dedup", "status"]
    assert [{c: r[c] for c in columns} for r in resumed] == [
        {c: r[c] for c in columns} for r in whole
    ]
    record = json.loads((out / "fig3.json").read_text())["rows"][0]
    assert record["resumed"] is True and record["replayed_evaluations"] == 3
    assert record["fit_time"] == pytest.approx(
        record["session_fit_time"] + record["replayed_seconds"]
    )
    assert not any(checkpoints.iterdir())  # removed once the row was written


def test_pr2_joint_in_progress_resumes_from_its_log(tmp_path, monkeypatch):
    from examples.pr2.arm import ARM_JOINTS
    from examples.pr2.learn import fit_inverse_dynamics

    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 21))
    tau = np.sin(X[:, :7]) + 0.05 * rng.normal(size=(300, 7))
    kwargs = dict(n_active=12, n_em_iter=2, progress=False, blas_threads=1)
    whole = fit_inverse_dynamics(X, tau, **kwargs)

    original = FileEvaluationLog.append

    def append(self, digest, evaluation):  # a kill during the second joint's fit
        original(self, digest, evaluation)
        if ARM_JOINTS[1] in self.path.parent.name and self.evaluated >= 4:
            raise Killed

    monkeypatch.setattr(FileEvaluationLog, "append", append)
    with pytest.raises(Killed):
        fit_inverse_dynamics(X, tau, checkpoint_dir=tmp_path, **kwargs)
    assert (tmp_path / f"{ARM_JOINTS[0]}.ggp").is_file()
    assert (tmp_path / f"{ARM_JOINTS[1]}.evaluations" / "output_0.log").is_file()
    monkeypatch.setattr(FileEvaluationLog, "append", original)
    replayed = []
    count = FileEvaluationLog.next

    def next_counted(self, digest):
        got = count(self, digest)
        replayed.append(got is not None)
        return got

    monkeypatch.setattr(FileEvaluationLog, "next", next_counted)
    resumed = fit_inverse_dynamics(X, tau, checkpoint_dir=tmp_path, **kwargs)
    assert sum(replayed) == 4
    assert np.array_equal(resumed.model.predict(X[:50]), whole.model.predict(X[:50]))
    assert not list(tmp_path.glob("*.evaluations"))  # removed with each joint's file


KILLED_FIT = """
import os, signal, sys
import numpy as np
import greedygp.checkpoint
from greedygp import FITCRegressor
greedygp.checkpoint.STATE_INTERVAL = float(sys.argv[2])  # 30 s by default: no state here
rng = np.random.default_rng(0)
X = rng.uniform(-3, 3, (300, 1))
y = np.sin(X[:, 0]) + 0.01 * rng.standard_normal(300)

def kill_after(progress):  # SIGKILL in the middle of the fit, after its 7th evaluation
    if progress.stage == "optimize" and progress.em_iteration == 7:
        os.kill(os.getpid(), signal.SIGKILL)

FITCRegressor(n_active=12, n_steps=30, lengthscale=0.2, random_state=None, blas_threads=1,
              checkpoint=sys.argv[1], callback=kill_after).fit(X, y)
"""


def test_a_killed_process_resumes_in_another(tmp_path):
    """A real SIGKILL of the fitting process; the resumed fit runs in this process."""
    import signal
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", KILLED_FIT, str(tmp_path), "30"], timeout=120,
                          env={"OPENBLAS_NUM_THREADS": "1", "PATH": ""})
    assert done.returncode == -signal.SIGKILL
    X, y = fitc_problem()
    kwargs = dict(n_active=12, n_steps=30, lengthscale=0.2, blas_threads=1)
    resumed = FITCRegressor(checkpoint=tmp_path, **kwargs).fit(X, y)
    stats = resumed.checkpoint_stats_[0]
    assert stats["replayed"] == 7 and stats["dropped"] == 0
    # the seed the killed process drew (random_state=None) was kept and reused
    (tmp_path / "whole").mkdir()
    (tmp_path / "whole" / "fit.json").write_bytes((tmp_path / "fit.json").read_bytes())
    whole = FITCRegressor(checkpoint=tmp_path / "whole", **kwargs).fit(X, y)
    assert whole.checkpoint_stats_[0]["replayed"] == 0
    assert resumed.nll_trace_ == whole.nll_trace_
    assert np.array_equal(resumed.predict(X, return_std=True), whole.predict(X, return_std=True))


# --- FITC's optimizer states and compacted logs -------------------------------------------


@pytest.fixture
def state_every_iteration(monkeypatch):
    """Save FITC's optimizer state at every iteration (it is every 30 s otherwise)."""
    import greedygp.checkpoint as checkpoint_module

    monkeypatch.setattr(checkpoint_module, "STATE_INTERVAL", 0.0)


@pytest.mark.parametrize("dtype, k", [("float64", 9), ("float32", 4), ("float32", 12)])
def test_fitc_resumes_from_its_state_with_a_compacted_log(
    tmp_path, interrupt_after, state_every_iteration, dtype, k
):
    """Interrupted after k evaluations, compacted, resumed: bitwise the uninterrupted fit,
    without the records before the state (float32: before and after its switch at 6)."""
    from greedygp.checkpoint import compact

    X, y = fitc_problem()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        plain = make_fitc(dtype=dtype).fit(X, y)
        interrupt_after(k)
        with pytest.raises(Interrupted):
            make_fitc(dtype=dtype, checkpoint=tmp_path).fit(X, y)
        interrupt_after(10**9)
        log = tmp_path / "output_0.log"
        before = log.stat().st_size
        fingerprint = {**json.loads((tmp_path / "fit.json").read_text()), "output": 0}
        with FileEvaluationLog(log, fingerprint) as opened:  # what the k evaluations took
            logged_seconds = sum(opened._read_record(offset, i).seconds
                                 for i, (offset, _) in enumerate(opened._records))
        (done,) = compact(tmp_path)
        position = done["position"]
        assert 0 < position <= k and done["bytes_before"] == before
        assert log.stat().st_size == done["bytes_after"] < before
        resumed = make_fitc(dtype=dtype, checkpoint=tmp_path).fit(X, y)
    switched = [w for w in caught if "from evaluation 6 on ran in float64" in str(w.message)]
    if dtype == "float32":  # the plain fit, the interrupted one past 6, and the resumed one
        assert len(switched) == (2 if k < 6 else 3)
    assert resumed.nll_trace_ == plain.nll_trace_
    assert np.array_equal(plain.predictors_[0].active_inputs, resumed.predictors_[0].active_inputs)
    assert np.array_equal(plain.predict(X, return_std=True), resumed.predict(X, return_std=True))
    stats = resumed.checkpoint_stats_[0]
    total = len(plain.nll_trace_[0])
    # the records after the state are replayed, in float32 too: its check of the start
    # (the log's first record, compacted away) belongs to the run the state goes on from
    assert stats["skipped"] == position and stats["replayed"] == k - position
    assert stats["evaluated"] == total - k and stats["dropped"] == 0
    # the skipped evaluations' time is counted as the replayed ones' is
    assert stats["replayed_seconds"] == pytest.approx(logged_seconds, rel=1e-9)


def test_a_state_beside_a_whole_log_skips_the_replay(tmp_path, interrupt_after,
                                                    state_every_iteration):
    X, y = fitc_problem()
    plain = make_fitc(dtype="float64").fit(X, y)
    resumed = resume_after(lambda **kw: make_fitc(dtype="float64", **kw), X, y, tmp_path, 10,
                           interrupt_after)
    assert resumed.nll_trace_ == plain.nll_trace_
    stats = resumed.checkpoint_stats_[0]
    assert stats["skipped"] > 0 and stats["replayed"] == 10 - stats["skipped"]
    # a refit of the finished checkpoint goes on from the last state: the same model
    again = make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert again.nll_trace_ == plain.nll_trace_ and again.checkpoint_stats_[0]["evaluated"] == 0


def test_a_compacted_log_reopens_and_checks_its_records(tmp_path, interrupt_after,
                                                      state_every_iteration):
    from greedygp.checkpoint import compact

    X, y = fitc_problem()
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    (done,) = compact(tmp_path)
    fingerprint = {**json.loads((tmp_path / "fit.json").read_text()), "output": 0}
    path = tmp_path / "output_0.log"
    with FileEvaluationLog(path, fingerprint) as log:
        assert log.base == done["position"] and len(log) == 9 - done["position"]
    data = bytearray(path.read_bytes())
    assert data[:8] == b"GGPELOG2"
    data[20] ^= 1  # the first record's position, covered by the header's CRC
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="header's checksum fails"):
        FileEvaluationLog(path, fingerprint)


def test_a_damaged_or_foreign_state_file_is_refused(tmp_path, interrupt_after,
                                                   state_every_iteration):
    X, y = fitc_problem()
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    state = tmp_path / "output_0.state"
    good = state.read_bytes()
    state.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="unreadable optimizer state"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    # a state of another fit (copied over): refused, never used
    other = tmp_path / "other"
    interrupt_after(9)
    with pytest.raises(Interrupted):
        make_fitc(dtype="float64", n_steps=29, checkpoint=other).fit(X, y)
    interrupt_after(10**9)
    state.write_bytes((other / "output_0.state").read_bytes())
    with pytest.raises(CheckpointError, match="written for another fit"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    state.write_bytes(good)
    plain = make_fitc(dtype="float64").fit(X, y)
    assert make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y).nll_trace_ == \
        plain.nll_trace_


def test_a_state_file_with_damaged_contents_is_refused_before_the_log_moves(
    tmp_path, interrupt_after, state_every_iteration
):
    """A whole archive (its CRCs pass) whose arrays no L-BFGS-B run holds: refused with
    the file named, and the log, past whose end the state lies, keeps its records."""
    X, y = fitc_problem()
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    state = tmp_path / "output_0.state"
    with np.load(state) as archive:
        arrays = {name: archive[name] for name in archive.files}
    meta = json.loads(arrays["meta"].tobytes())
    meta["log_position"] = 10**6  # as if the log had lost its tail
    arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)
    arrays["wa"][0] = np.nan
    np.savez(state, **arrays)
    state.with_suffix(".state.npz").rename(state)
    log = tmp_path / "output_0.log"
    before = log.read_bytes()
    with pytest.raises(CheckpointError, match=r"output_0\.state: .*it is damaged"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert log.read_bytes() == before


def test_compact_refuses_a_checkpoint_in_use(tmp_path):
    from greedygp.checkpoint import compact

    X, y = fitc_problem()
    make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    fingerprint = {**json.loads((tmp_path / "fit.json").read_text()), "output": 0}
    (tmp_path / "output_0.state").write_bytes(b"")  # compact reads no state while it is busy
    with FileEvaluationLog(tmp_path / "output_0.log", fingerprint):
        with pytest.raises(CheckpointBusyError):
            compact(tmp_path)
    with pytest.raises(CheckpointError, match="no readable fit.json"):
        compact(tmp_path / "missing")


def test_a_killed_process_resumes_in_another_from_its_state(tmp_path):
    """SIGKILL with a state saved at every iteration, the log compacted, the fit resumed
    here: nothing of L-BFGS-B lives outside the state file."""
    import signal
    import subprocess
    import sys

    from greedygp.checkpoint import compact

    done = subprocess.run([sys.executable, "-c", KILLED_FIT, str(tmp_path), "0"], timeout=120,
                          env={"OPENBLAS_NUM_THREADS": "1", "PATH": ""})
    assert done.returncode == -signal.SIGKILL
    (compacted,) = compact(tmp_path)
    assert compacted["position"] > 0
    X, y = fitc_problem()
    kwargs = dict(n_active=12, n_steps=30, lengthscale=0.2, blas_threads=1)
    resumed = FITCRegressor(checkpoint=tmp_path, **kwargs).fit(X, y)
    assert resumed.checkpoint_stats_[0]["skipped"] == compacted["position"]
    (tmp_path / "whole").mkdir()
    (tmp_path / "whole" / "fit.json").write_bytes((tmp_path / "fit.json").read_bytes())
    whole = FITCRegressor(checkpoint=tmp_path / "whole", **kwargs).fit(X, y)
    assert resumed.nll_trace_ == whole.nll_trace_
    assert np.array_equal(resumed.predict(X, return_std=True), whole.predict(X, return_std=True))


def interrupted_under_old_code(tmp_path, interrupt_after, monkeypatch):
    """A FITC fit interrupted after 9 evaluations in a checkpoint of "other code" (another
    source digest), the real code back in place; ``(X, y, uninterrupted fit, real digest,
    rekey)``."""
    import greedygp.checkpoint as checkpoint_module

    X, y = fitc_problem()
    plain = make_fitc(dtype="float64").fit(X, y)
    real_digest = checkpoint_module._source_digest()
    monkeypatch.setattr(checkpoint_module, "_source_digest", lambda: "0" * 64)  # "old code"
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    monkeypatch.setattr(checkpoint_module, "_source_digest", lambda: real_digest)  # "new code"
    return X, y, plain, real_digest, checkpoint_module.rekey


def test_rekey_moves_a_checkpoint_to_other_code_and_the_records_still_replay(
    tmp_path, interrupt_after, monkeypatch
):
    """greedygp.checkpoint.rekey: a checkpoint of "other code" (another source digest)
    is refused; rekeyed, it resumes and replays every record bitwise."""
    X, y, plain, real_digest, rekey = interrupted_under_old_code(
        tmp_path, interrupt_after, monkeypatch
    )
    (tmp_path / "output_0.state").unlink(missing_ok=True)  # the "old code" had no states
    with pytest.raises(CheckpointError, match="written for another fit"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    done = rekey(tmp_path)
    assert done["old_code"] == "0" * 64 and done["new_code"] == real_digest
    resumed = make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert resumed.checkpoint_stats_[0]["replayed"] == 9
    assert resumed.nll_trace_ == plain.nll_trace_
    assert np.array_equal(plain.predict(X, return_std=True), resumed.predict(X, return_std=True))
    # a log in use is not rewritten
    fingerprint = {**json.loads((tmp_path / "fit.json").read_text()), "output": 0}
    with FileEvaluationLog(tmp_path / "output_0.log", fingerprint):
        with pytest.raises(CheckpointBusyError):
            rekey(tmp_path)
    with pytest.raises(CheckpointError, match="no readable fit.json"):
        rekey(tmp_path / "not_a_checkpoint")


def test_rekey_moves_a_checkpoint_with_an_optimizer_state(
    tmp_path, interrupt_after, state_every_iteration, monkeypatch
):
    """The state's meta holds the fit's fingerprint too: rekeyed with the log (by the
    command line, benchmarks/rekey_checkpoint.py), the resumed fit goes on from it (else
    it is refused as another fit's)."""
    from benchmark_scripts import load_benchmark

    X, y, plain, real_digest, _ = interrupted_under_old_code(
        tmp_path, interrupt_after, monkeypatch
    )
    state = tmp_path / "output_0.state"
    with np.load(state) as archive:
        arrays_before = {name: archive[name] for name in archive.files if name != "meta"}
    assert load_benchmark("rekey_checkpoint").main([str(tmp_path)]) == 0
    assert json.loads((tmp_path / "fit.json").read_text())["code"] == real_digest
    with np.load(state) as archive:
        assert sorted(archive.files) == sorted([*arrays_before, "meta"])
        assert all(np.array_equal(archive[k], v) for k, v in arrays_before.items())
    resumed = make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    stats = resumed.checkpoint_stats_[0]
    assert stats["skipped"] > 0 and stats["replayed"] == 9 - stats["skipped"]
    assert resumed.nll_trace_ == plain.nll_trace_
    assert np.array_equal(plain.predict(X, return_std=True), resumed.predict(X, return_std=True))


def test_a_state_past_the_end_of_its_log_resumes_bitwise(tmp_path, interrupt_after,
                                                        state_every_iteration):
    """A log that lost its tail (the records up to the state's position and after it):
    the state still stands for them, and the log starts again at its position."""
    X, y = fitc_problem()
    plain = make_fitc(dtype="float64").fit(X, y)
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    fingerprint = {**json.loads((tmp_path / "fit.json").read_text()), "output": 0}
    path = tmp_path / "output_0.log"
    with np.load(tmp_path / "output_0.state") as archive:
        position = json.loads(archive["meta"].tobytes())["log_position"]
    assert 2 <= position <= 9
    with FileEvaluationLog(path, fingerprint) as log:
        cut = log._records[position - 2][0]  # records position - 2 on are lost
    with path.open("r+b") as f:
        f.truncate(cut)
    resumed = make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert resumed.nll_trace_ == plain.nll_trace_
    assert np.array_equal(plain.predict(X, return_std=True), resumed.predict(X, return_std=True))
    stats = resumed.checkpoint_stats_[0]
    assert stats["skipped"] == position and stats["replayed"] == 0
    assert stats["evaluated"] == len(plain.nll_trace_[0]) - position
    with FileEvaluationLog(path, fingerprint) as log:
        assert log.base == position and len(log) == stats["evaluated"]


# --- defects found by the checkpoint audit ------------------------------------------------


def compacted_fitc(tmp_path, interrupt_after):
    """A float64 ``make_fitc`` fit interrupted after 9 evaluations and compacted;
    ``(X, y, position, {name: bytes} of the directory's files)``."""
    from greedygp.checkpoint import compact

    X, y = fitc_problem()
    interrupt_fitc(tmp_path, 9, interrupt_after, X, y)
    (done,) = compact(tmp_path)
    assert done["position"] > 0
    files = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    return X, y, done["position"], files


def test_a_compacted_log_without_its_state_is_refused_not_wiped(
    tmp_path, interrupt_after, state_every_iteration
):
    """The state removed: the fit restarted at evaluation 0 and emptied the compacted
    log, without a word. Now refused, naming the compaction, and no file changes."""
    X, y, position, files = compacted_fitc(tmp_path, interrupt_after)
    (tmp_path / "output_0.state").unlink()
    with pytest.raises(CheckpointError, match=rf"compacted at evaluation {position} .*"
                       r"output_0\.state is missing.*remove the checkpoint directory"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert (tmp_path / "output_0.log").read_bytes() == files["output_0.log"]


def test_a_compacted_log_whose_state_another_scipy_wrote_is_refused(
    tmp_path, interrupt_after, state_every_iteration, monkeypatch
):
    """Another SciPy (the state's run key holds its version): refused, naming both
    versions; the log and the state are left as they were, and resume under the SciPy
    that wrote them."""
    import scipy

    X, y, position, files = compacted_fitc(tmp_path, interrupt_after)
    real = scipy.__version__
    monkeypatch.setattr(scipy, "__version__", real + "+other")
    with pytest.raises(CheckpointError, match=rf"compacted at evaluation {position} .*"
                       rf"written under SciPy {real} and this is SciPy {real}\+other.*"
                       rf"install SciPy {real}"):
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == files
    monkeypatch.setattr(scipy, "__version__", real)
    resumed = make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert resumed.checkpoint_stats_[0]["skipped"] == position
    assert resumed.nll_trace_ == make_fitc(dtype="float64").fit(X, y).nll_trace_


def test_a_compacted_log_asked_for_a_record_before_its_first_is_left_as_it_is(tmp_path):
    """No state loaded at all (no store, or SciPy's L-BFGS-B not the driver's): the log
    emptied itself at the first ``next``; now it raises and keeps its records."""
    from greedygp._optimize import OptimizerState
    from greedygp.checkpoint import FileOptimizerState, compact

    fp = {"code": "x", "seed": 1}
    (tmp_path / "fit.json").write_text(json.dumps(fp))
    with FileEvaluationLog(tmp_path / "output_0.log", {**fp, "output": 0}) as log:
        for i in range(4):
            log.append(argument_digest(np.full(2, float(i))), Evaluation(i, np.zeros(2)))
            if i == 1:
                FileOptimizerState(tmp_path / "output_0.state", {**fp, "output": 0}, log).save(
                    b"k", OptimizerState({"x": np.zeros(2)}, {}))
    compact(tmp_path)
    before = (tmp_path / "output_0.log").read_bytes()
    with FileEvaluationLog(tmp_path / "output_0.log", {**fp, "output": 0}) as log:
        assert log.base == 2 and len(log) == 2
        with pytest.raises(CheckpointError, match="compacted at evaluation 2 .*evaluation 0"):
            log.next(argument_digest(np.full(2, 0.0)))
    assert (tmp_path / "output_0.log").read_bytes() == before


def test_a_damaged_state_beside_a_compacted_log_is_not_advised_away(
    tmp_path, interrupt_after, state_every_iteration
):
    """"remove it (the fit then replays its evaluation log)" is wrong for a compacted
    log: it has no records before the state to replay."""
    X, y, position, files = compacted_fitc(tmp_path, interrupt_after)
    state = tmp_path / "output_0.state"
    state.write_bytes(files["output_0.state"][:100])
    with pytest.raises(CheckpointError, match="unreadable optimizer state") as refused:
        make_fitc(dtype="float64", checkpoint=tmp_path).fit(X, y)
    assert "replays its evaluation log" not in str(refused.value)
    assert f"compacted at evaluation {position}" in str(refused.value)
    assert (tmp_path / "output_0.log").read_bytes() == files["output_0.log"]


def old_code_checkpoint(directory, fit=None):
    """A synthetic checkpoint of "old code": fit.json, two logs of one record and a state
    for output 0; ``{name: bytes}`` of its files."""
    from greedygp._optimize import OptimizerState
    from greedygp.checkpoint import FileOptimizerState

    directory.mkdir(exist_ok=True)
    fp = {"code": "0" * 64, "library": "greedygp old", "seed": 1} if fit is None else fit
    (directory / "fit.json").write_text(json.dumps(fp))
    for j in range(2):
        with FileEvaluationLog(directory / f"output_{j}.log", {**fp, "output": j}) as log:
            log.append(argument_digest(np.full(2, float(j))), Evaluation(1.0 + j, np.ones(2)))
            if j == 0:
                FileOptimizerState(directory / "output_0.state", {**fp, "output": 0}, log).save(
                    b"k", OptimizerState({"x": np.arange(2.0)}, {}))
    return {p.name: p.read_bytes() for p in directory.iterdir()}


def test_rekey_cut_short_can_be_run_again(tmp_path, monkeypatch):
    """Killed after rewriting the first log: nothing opened the checkpoint afterwards
    (the rerun opened every log with the old fingerprint). Now the rerun completes it."""
    import greedygp.checkpoint as checkpoint_module

    old_code_checkpoint(tmp_path)
    real, writes = checkpoint_module.write_atomically, []

    def dying(path, data):
        writes.append(Path(path).name)
        if len(writes) == 2:
            raise KeyboardInterrupt("killed during rekey")
        real(path, data)

    monkeypatch.setattr(checkpoint_module, "write_atomically", dying)
    with pytest.raises(KeyboardInterrupt):
        checkpoint_module.rekey(tmp_path)
    monkeypatch.setattr(checkpoint_module, "write_atomically", real)
    assert writes == ["output_0.log", "output_1.log"]  # one log under the new fingerprint
    done = checkpoint_module.rekey(tmp_path)
    assert done["old_code"] == "0" * 64 and done["new_code"] == checkpoint_module._source_digest()
    assert len(done["logs"]) == 2 and len(done["states"]) == 1
    new = json.loads((tmp_path / "fit.json").read_text())
    assert new["code"] == done["new_code"]
    for j in range(2):
        with FileEvaluationLog(tmp_path / f"output_{j}.log", {**new, "output": j}) as log:
            assert log.next(argument_digest(np.full(2, float(j)))).value == 1.0 + j
    with np.load(tmp_path / "output_0.state") as archive:
        assert json.loads(archive["meta"].tobytes())["fingerprint"] == {**new, "output": 0}
    assert checkpoint_module.rekey(tmp_path)["old_code"] == done["new_code"]  # again: a no-op


@pytest.mark.parametrize("fit, stray, match", [
    ({"seed": 1}, None, "no code digest"),
    ([1], None, "a JSON list, not an object"),
    (None, "output_old.log", r"output_old\.log: not a file of this checkpoint"),
    (None, "output_1x.state", r"output_1x\.state: not a file of this checkpoint"),
])
def test_rekey_checks_everything_before_writing_anything(tmp_path, fit, stray, match):
    """fit.json without 'code' (KeyError after the files were rewritten), a stray
    output_old.log (ValueError from int()), fit.json a list (TypeError): now a
    CheckpointError, and no file changes."""
    from greedygp.checkpoint import rekey

    old_code_checkpoint(tmp_path)
    if fit is not None:
        (tmp_path / "fit.json").write_text(json.dumps(fit))
    if stray is not None:
        (tmp_path / stray).write_bytes(b"")
    files = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(CheckpointError, match=match):
        rekey(tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == files


def test_compact_refuses_a_bad_fit_json_or_a_stray_file(tmp_path):
    from greedygp.checkpoint import compact

    old_code_checkpoint(tmp_path)
    (tmp_path / "output_old.state").write_bytes(b"")
    files = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(CheckpointError, match=r"output_old\.state: not a file"):
        compact(tmp_path)
    (tmp_path / "fit.json").write_text("[1]")
    with pytest.raises(CheckpointError, match="no readable fit.json .*a JSON list"):
        compact(tmp_path)
    del files["fit.json"]
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.name != "fit.json"} == files


def test_compact_leaves_a_state_without_a_log_alone(tmp_path):
    """The log was created (and reported at bytes_before 57, a file that did not exist)."""
    from greedygp.checkpoint import compact

    old_code_checkpoint(tmp_path)
    (tmp_path / "output_0.log").unlink()
    assert compact(tmp_path) == []
    assert not (tmp_path / "output_0.log").exists()


def test_a_refused_second_opener_leaves_the_live_log_as_it_is(tmp_path, monkeypatch):
    """A second fit that found no log, then opened it after the first fit had created and
    written it, opened it with "w+b": truncated before its lock was refused."""
    path = tmp_path / "a.log"
    write_log(path)
    with FileEvaluationLog(path, fingerprint()) as live:
        before = path.read_bytes()
        is_file = Path.is_file
        # the second fit looked before the first one created the file
        monkeypatch.setattr(Path, "is_file", lambda self: self != path and is_file(self))
        with pytest.raises(CheckpointBusyError):
            FileEvaluationLog(path, fingerprint())
        monkeypatch.undo()
        assert path.read_bytes() == before
        live.seek(3)
        live.append(argument_digest(np.full(4, 3.0)), Evaluation(3.0, np.zeros(4)))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 4 and log.dropped == 0


def test_a_log_replaced_between_open_and_lock_is_opened_again(tmp_path, monkeypatch):
    """compact (another process) renames a new log over the old one while a fit is between
    its open and its flock: the fit locked and appended to the replaced file, and its
    records were lost. Now it sees the file changed and opens the new one."""
    import types

    import greedygp.checkpoint as checkpoint_module
    from greedygp._optimize import OptimizerState
    from greedygp.checkpoint import FileOptimizerState, compact

    fp = {"code": "x", "seed": 1, "output": 0}
    (tmp_path / "fit.json").write_text(json.dumps({"code": "x", "seed": 1}))
    path = tmp_path / "output_0.log"
    with FileEvaluationLog(path, fp) as log:
        for i in range(4):
            log.append(argument_digest(np.full(2, float(i))), Evaluation(i, np.zeros(2)))
        FileOptimizerState(tmp_path / "output_0.state", fp, log).save(
            b"k", OptimizerState({"x": np.zeros(2)}, {}))
    real = checkpoint_module.fcntl
    armed = [True]

    def flock(fd, operation):
        if armed.pop() if armed else False:
            assert compact(tmp_path)[0]["position"] == 4  # between this open and its lock
        return real.flock(fd, operation)

    monkeypatch.setattr(checkpoint_module, "fcntl", types.SimpleNamespace(
        flock=flock, LOCK_EX=real.LOCK_EX, LOCK_NB=real.LOCK_NB))
    with FileEvaluationLog(path, fp) as log:
        assert (log.base, len(log)) == (4, 0)  # the compacted log
        log.seek(4)
        log.append(argument_digest(np.full(2, 4.0)), Evaluation(4, np.zeros(2)))
    monkeypatch.undo()
    with FileEvaluationLog(path, fp) as log:
        assert (log.base, len(log)) == (4, 1)


def test_two_fits_starting_at_once_agree_on_the_drawn_seed(tmp_path):
    """random_state=None: a second fit wrote its fit.json while the first one drew its
    seed; the first one then overwrote it with its own seed, and the checkpoint refused
    the second fit's log ever after. Now the first one reads the winner's fit.json."""
    from greedygp.checkpoint import FitCheckpoint

    X, Y, est = np.zeros((5, 2)), np.zeros((5, 1)), SparseGPRegressor(random_state=None)
    second = {}

    def draw_first(random_state):
        # the second fit starts (and works) between the first one's look and its write
        other = FitCheckpoint(tmp_path, est, X, Y, None, lambda rs: 222)
        second["log"] = other.log(0)
        second["log"].append(argument_digest(np.zeros(3)), Evaluation(1.0, np.zeros(3)))
        return 111

    first = FitCheckpoint(tmp_path, est, X, Y, None, draw_first)
    assert first.seed == 222 and json.loads((tmp_path / "fit.json").read_text())["seed"] == 222
    with pytest.raises(CheckpointBusyError):
        first.log(0)
    second["log"].close()  # killed
    again = FitCheckpoint(tmp_path, est, X, Y, None, lambda rs: 333)
    with again.log(0) as log:
        assert again.seed == 222 and len(log) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.json", "output_0.log"]


def test_fit_json_is_created_where_hard_links_are_not_available(tmp_path, monkeypatch):
    import os

    from greedygp.checkpoint import FitCheckpoint

    def no_link(src, dst):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    X, Y, est = np.zeros((5, 2)), np.zeros((5, 1)), SparseGPRegressor(random_state=None)
    first = FitCheckpoint(tmp_path, est, X, Y, None, lambda rs: 7)
    assert FitCheckpoint(tmp_path, est, X, Y, None, lambda rs: 8).seed == first.seed == 7
    assert [p.name for p in tmp_path.iterdir()] == ["fit.json"]


def test_an_unreadable_fit_json_is_advised_away_with_its_directory(tmp_path):
    """"remove it to start afresh": with random_state=None the refit then draws another
    seed, and every log (headed by the old one) is refused."""
    X, y = problem(n=60)
    kwargs = dict(n_active=5, n_em_iter=1, random_state=None, checkpoint=tmp_path)
    SparseGPRegressor(**kwargs).fit(X, y)
    (tmp_path / "fit.json").write_text("{trunc")
    with pytest.raises(CheckpointError, match=r"fit.json: unreadable .*remove it together "
                       rf"with the rest of the checkpoint directory '{tmp_path}'"):
        SparseGPRegressor(**kwargs).fit(X, y)


@pytest.mark.parametrize("zeros_from", ["payload", "record header"])
def test_a_last_record_with_a_zero_filled_end_is_dropped(tmp_path, zeros_from):
    """Power loss: the file's size reached the disk, the end of the last record's bytes
    did not (zeros). It was refused as a checksum failure, with the advice to remove the
    whole directory (the fsynced records before it too)."""
    path = tmp_path / "a.log"
    write_log(path, n=3, p=50)
    with FileEvaluationLog(path, fingerprint()) as log:
        last = log._records[2][0]
    data = bytearray(path.read_bytes())
    start = len(data) - 200 if zeros_from == "payload" else last + 4  # after its marker
    data[start:] = bytes(len(data) - start)
    path.write_bytes(bytes(data))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 2 and log.dropped == 1
        for i in range(2):
            assert log.next(argument_digest(np.full(50, float(i)))).value == i
    assert path.stat().st_size == last
    # a last record damaged otherwise (its end not zero) is still corruption
    write_log(path.with_name("b.log"), n=3, p=50)
    data = bytearray(path.with_name("b.log").read_bytes())
    data[-100] ^= 0xFF
    path.with_name("b.log").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum of record 2 .* fails"):
        FileEvaluationLog(path.with_name("b.log"), fingerprint())


@pytest.mark.parametrize("size", [10, 4096])
def test_a_log_of_zero_bytes_only_starts_again(tmp_path, size):
    """Its header never reached the disk (only the file's size did): it was refused as
    "not a greedygp evaluation log", with no advice."""
    path = tmp_path / "a.log"
    path.write_bytes(bytes(size))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 0 and log.base == 0
        log.append(argument_digest(np.zeros(4)), Evaluation(0.0, np.zeros(4)))
    with FileEvaluationLog(path, fingerprint()) as log:
        assert len(log) == 1 and log.dropped == 0
    (tmp_path / "b.log").write_bytes(bytes(8) + b"x")  # not zeros only: still refused
    with pytest.raises(CheckpointError, match="not a greedygp evaluation log"):
        FileEvaluationLog(tmp_path / "b.log", fingerprint())
