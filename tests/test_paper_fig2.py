"""benchmarks/paper_fig2.py: the paper's grid, and resuming an interrupted run."""

from __future__ import annotations

from collections import Counter

import pytest
from benchmark_scripts import csv_rows, load_benchmark

from greedygp.datasets import DATA_ENV, data_root

needs_data = pytest.mark.skipif(
    not (data_root() / "Sarcos_data.mat").is_file(),
    reason=f"IAS SARCOS data not found in {data_root()} (set ${DATA_ENV})",
)


@pytest.fixture(scope="module")
def fig2():
    return load_benchmark("paper_fig2")


_rows = csv_rows


def test_paper_configuration_is_the_papers_grid(fig2):
    a = fig2.parse_args(["--paper"])
    jobs = fig2.jobs(a)
    grid = list(range(200, 2001, 200))
    per_m = Counter(method for method, _, _ in jobs)
    expected = {"dtc-me": 1, "dtc-ig": 1, "dtc-cs": 1, "dtc-sb": 1, "dtc-random": 10, "fitc": 1}
    assert per_m == {k: v * len(grid) for k, v in expected.items()}
    for method, count in expected.items():
        for m in grid:
            seeds = sorted(s for meth, mm, s in jobs if meth == method and mm == m)
            assert seeds == list(range(count)), (method, m, seeds)
    # B = 1, 10 EM steps, all rows for the M-steps and for FITC (150 + m/4 steps)
    assert a.batch_size == 1 and a.n_em_iter == 10 and a.fitc_steps is None
    assert a.m_step_max_samples is None and a.fitc_opt_samples is None and a.n_train is None
    assert a.resume and a.out == "results/fig2-paper"


def test_paper_and_tiny_are_exclusive(fig2):
    with pytest.raises(SystemExit):
        fig2.parse_args(["--paper", "--tiny"])


def test_method_seeds_override(fig2):
    a = fig2.parse_args(["--m", "200", "--methods", "me", "random", "sb", "--seeds", "3",
                         "--method-seeds", "random=5"])
    counts = Counter(method for method, _, _ in fig2.jobs(a))
    assert counts == {"dtc-me": 1, "dtc-random": 5, "dtc-sb": 3}
    with pytest.raises(SystemExit):
        fig2.parse_args(["--method-seeds", "random=0"])


@pytest.mark.data
@needs_data
def test_tiny_run_resumes_after_interruption(fig2, tmp_path):
    args = ["--tiny", "--out", str(tmp_path)]
    n_jobs = len(fig2.jobs(fig2.parse_args(args)))
    out = fig2.main(args)
    full = _rows(out / "fig2.csv")
    assert len(full) == n_jobs and all(r["status"] == "ok" for r in full)

    # an interrupted run: three rows written, the third failed, the fourth cut mid-line
    header = ",".join(full[0].keys())
    kept = full[:3]
    kept[2] = dict(kept[2], status="error: MemoryError")
    lines = [header] + [",".join(r.values()) for r in kept]
    (out / "fig2.csv").write_text("\n".join(lines) + "\n" + ",".join(full[3].values())[:12])
    fig2.main(args + ["--resume"])
    rows = _rows(out / "fig2.csv")
    ok = [r for r in rows if r["status"] == "ok"]
    keys = Counter((r["method"], r["m"], r["seed"]) for r in ok)
    assert len(keys) == n_jobs and set(keys.values()) == {1}, keys  # each fit once, none lost
    # the two finished fits were kept, not refitted
    assert [r["fit_time"] for r in ok[:2]] == [r["fit_time"] for r in full[:2]]

    # resuming a complete run fits nothing
    fig2.main(args + ["--resume"])
    assert len(_rows(out / "fig2.csv")) == len(rows)

    # and results of another configuration are not mixed in
    with pytest.raises(SystemExit, match="another configuration"):
        fig2.main(args + ["--resume", "--batch-size", "2"])


@needs_data
def test_a_fit_held_by_another_process_is_skipped(fig2, tmp_path):
    from _paper_common import job_claim

    args = ["--tiny", "--out", str(tmp_path)]
    jobs = fig2.jobs(fig2.parse_args(args))
    method, m, seed = jobs[1]
    # "another process" holds the second fit (flock conflicts across open files)
    with job_claim(tmp_path / "claims" / f"{method}_m{m}_seed{seed}.lock") as mine:
        assert mine
        with job_claim(tmp_path / "claims" / f"{method}_m{m}_seed{seed}.lock") as again:
            assert not again
        fig2.main(args)
    rows = _rows(tmp_path / "fig2.csv")
    keys = {(r["method"], int(float(r["m"])), int(float(r["seed"]))) for r in rows}
    assert len(rows) == len(jobs) - 1 and (method, m, seed) not in keys
    # once it is free, a resumed run fits only that one
    fig2.main(args + ["--resume"])
    rows = _rows(tmp_path / "fig2.csv")
    assert len(rows) == len(jobs) and (rows[-1]["method"], int(float(rows[-1]["m"]))) == (method, m)


def test_result_writers_of_two_processes_share_one_folder(fig2, tmp_path):
    import json

    from _paper_common import ResultWriter

    fields = ["method", "m", "seed", "nmse", "status"]
    key = ("method", "m", "seed")
    first = ResultWriter(tmp_path, "fig2", {"who": 1}, fields, key=key)
    second = ResultWriter(tmp_path, "fig2", {"who": 2}, fields, resume=True, key=key)
    first.add({"method": "dtc-me", "m": 200, "seed": 0, "nmse": 0.1, "status": "ok",
               "resumed": True})
    assert not second.done(method="dtc-me", m=200.0, seed=0.0, status="ok")
    second.refresh()  # sees the row the other process appended
    assert second.done(method="dtc-me", m=200.0, seed=0.0, status="ok")
    second.add({"method": "fitc", "m": 200, "seed": 0, "nmse": 0.2, "status": "ok",
                "replayed_evaluations": 3})
    rows = json.loads((tmp_path / "fig2.json").read_text())["rows"]
    by_method = {r["method"]: r for r in rows}
    assert len(rows) == 2 and by_method["dtc-me"]["resumed"] is True  # the first's extra kept
    assert by_method["fitc"]["replayed_evaluations"] == 3
    assert len(_rows(tmp_path / "fig2.csv")) == 2
    with pytest.raises(ValueError, match="key"):
        ResultWriter(tmp_path, "other", {}, fields).refresh()


def test_first_runs_those_methods_fits_first_and_changes_nothing_else(fig2):
    plain = fig2.jobs(fig2.parse_args(["--paper"]))
    first = fig2.jobs(fig2.parse_args(["--paper", "--first", "fitc"]))
    assert sorted(first) == sorted(plain)
    assert first[:10] == [("fitc", m, 0) for m in range(200, 2001, 200)]
    assert first[10:] == [j for j in plain if j[0] != "fitc"]
    with pytest.raises(SystemExit):
        fig2.parse_args(["--first", "fitcc"])
