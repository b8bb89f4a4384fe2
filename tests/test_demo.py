"""The ``make demo`` script (examples/demo.py) at a tiny size.

Skipped when the optional ``robot`` extra (mujoco, example-robot-data) is absent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pr2_available import require_pr2

require_pr2("matplotlib")

from examples import demo  # noqa: E402
from examples.pr2.collect import Dataset  # noqa: E402


def test_defaults_are_the_paper_like_problem():
    a = demo.parse_args([])
    assert a.n_train >= 20_000 and a.n_test >= 1000
    assert a.n_active == 200 and a.batch_size > 1


def test_tiny_demo_runs_and_tests_on_other_motions(tmp_path, capsys):
    summary = demo.main(["--tiny", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert "NMSE" in text and "fit time" in text
    for name in demo.METHODS:
        res = summary["results"][name]
        assert len(res["nmse"]) == 7 and all(np.isfinite(res["nmse"]))
        assert res["fit_s"] > 0
    assert (tmp_path / "demo.png").stat().st_size > 1000
    assert json.loads((tmp_path / "demo.json").read_text())["mean_nmse"].keys() == set(
        demo.METHODS)
    train = Dataset.load(tmp_path / "train_seed0_episode10s.npz")
    test = Dataset.load(tmp_path / "test_seed1000_episode10s.npz")
    assert train.has_measurements and test.has_measurements
    X, Xt = train.inputs("measured"), test.inputs("measured")
    assert X.shape == (1500, 21) and Xt.shape == (300, 21)
    # the test motions are other trajectories: no test row is near any training row
    # in joint angles (the nearest is farther than the encoder resolution)
    d2 = ((Xt[:, None, :7] - X[None, :, :7]) ** 2).sum(-1).min(axis=1)
    assert np.all(d2 > 1e-6)
    # a second run reuses the cached data
    again = demo.main(["--tiny", "--out", str(tmp_path)])
    assert again["results"]["me"]["nmse"] == pytest.approx(summary["results"]["me"]["nmse"])


def test_bad_options_are_refused():
    with pytest.raises(SystemExit):
        demo.parse_args(["--n-active", "0"])
    with pytest.raises(SystemExit):
        demo.parse_args(["--n-train", "100", "--n-active", "200"])


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "demo.png").write_bytes(b"")
    with pytest.raises(SystemExit):
        demo.parse_args(["--out", str(tmp_path / "demo.png")])
    assert "is a file" in capsys.readouterr().err


def test_sod_baseline_runs_under_the_blas_thread_limit(tmp_path, monkeypatch):
    # --blas-threads limited only the DTC fits: the scikit-learn baseline it is timed
    # against ran on every BLAS thread
    from threadpoolctl import threadpool_info, threadpool_limits

    seen = []
    fit_sod = demo.fit_sod

    def recording(*args, **kwargs):
        seen.extend(p["num_threads"] for p in threadpool_info())
        return fit_sod(*args, **kwargs)

    monkeypatch.setattr(demo, "fit_sod", recording)
    with threadpool_limits(2):
        demo.main(["--tiny", "--out", str(tmp_path), "--blas-threads", "1"])
    assert seen and max(seen) == 1
