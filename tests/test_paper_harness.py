"""The paper benchmarks' harness (benchmarks/_paper_common.py, paper_fig3.py,
results_tables.py): resuming, the JSON records, stale checkpoints, the tables."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from benchmark_scripts import csv_rows, load_benchmark

from greedygp.datasets import DATA_ENV, Dataset, data_root

needs_data = pytest.mark.skipif(
    not (data_root() / "Sarcos_data.mat").is_file(),
    reason=f"IAS SARCOS data not found in {data_root()} (set ${DATA_ENV})",
)
FIELDS = ["method", "m", "seed", "nmse", "status"]
KEY = ("method", "m", "seed")


_load = load_benchmark
_rows = csv_rows


@pytest.mark.parametrize("key", [KEY, None])
def test_a_resumed_writer_ends_a_line_cut_by_a_kill(tmp_path, key):
    from _paper_common import ResultWriter

    ResultWriter(tmp_path, "r", {}, FIELDS, key=key).add(
        {"method": "dtc-me", "m": 10, "seed": 0, "nmse": 0.1, "status": "ok"})
    with (tmp_path / "r.csv").open("a") as f:
        f.write("dtc-random,10,0,0.0")  # the next row, cut short
    ResultWriter(tmp_path, "r", {}, FIELDS, resume=True, key=key).add(
        {"method": "fitc", "m": 10, "seed": 0, "nmse": 0.2, "status": "ok"})
    rows = _rows(tmp_path / "r.csv")
    assert rows[-1] == {"method": "fitc", "m": "10", "seed": "0", "nmse": "0.2", "status": "ok"}
    assert rows[0]["status"] == "ok" and rows[1]["status"] is None  # the cut row: no status


@pytest.mark.parametrize("key", [KEY, None])
def test_the_json_keeps_every_session_and_each_rows_code(tmp_path, key):
    from _paper_common import ResultWriter

    first = {"code_version": "aaa", "date_utc": "2026-01-01 00:00:00"}
    second = {"code_version": "bbb", "date_utc": "2026-01-02 00:00:00"}
    ResultWriter(tmp_path, "r", first, FIELDS, key=key).add(
        {"method": "dtc-me", "m": 10, "seed": 0, "nmse": 0.1, "status": "ok", "resumed": True})
    ResultWriter(tmp_path, "r", second, FIELDS, resume=True, key=key).add(
        {"method": "fitc", "m": 10, "seed": 0, "nmse": 0.2, "status": "ok"})
    meta = json.loads((tmp_path / "r.json").read_text())
    assert meta["machine"] == second and meta["sessions"] == [first, second]
    by_method = {r["method"]: r for r in meta["rows"]}
    assert by_method["dtc-me"]["code_version"] == "aaa"  # not the resuming session's
    assert by_method["dtc-me"]["resumed"] is True  # the first session's extra is kept
    assert by_method["fitc"]["code_version"] == "bbb"
    assert by_method["fitc"]["session"] == second["date_utc"]


@pytest.mark.parametrize("key", [KEY, None])
def test_a_fresh_run_does_not_keep_the_old_runs_json_rows(tmp_path, key):
    from _paper_common import ResultWriter

    ResultWriter(tmp_path, "r", {"run": 1}, FIELDS, key=key).add(
        {"method": "dtc-me", "m": 10, "seed": 0, "nmse": 0.1, "status": "ok"})
    ResultWriter(tmp_path, "r", {"run": 2}, FIELDS, key=key).add(  # no resume: starts afresh
        {"method": "fitc", "m": 10, "seed": 0, "nmse": 0.2, "status": "ok"})
    meta = json.loads((tmp_path / "r.json").read_text())
    assert [r["method"] for r in meta["rows"]] == ["fitc"]
    assert meta["sessions"] == [{"run": 2}]


def test_a_json_row_that_disagrees_with_the_csv_is_not_kept(tmp_path):
    from _paper_common import ResultWriter

    w = ResultWriter(tmp_path, "r", {}, FIELDS, key=KEY)
    w.add({"method": "dtc-me", "m": 10, "seed": 0, "status": "error: MemoryError"})
    # another process retried it: its row reached the CSV, its JSON flush did not (killed)
    with (tmp_path / "r.csv").open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=FIELDS).writerow(
            {"method": "dtc-me", "m": 10, "seed": 0, "nmse": 0.1, "status": "ok"})
    other = ResultWriter(tmp_path, "r", {}, FIELDS, resume=True, key=KEY)
    other.add({"method": "fitc", "m": 10, "seed": 0, "nmse": 0.2, "status": "ok"})
    rows = {r["method"]: r for r in json.loads((tmp_path / "r.json").read_text())["rows"]}
    assert rows["dtc-me"]["status"] == "ok" and rows["dtc-me"]["nmse"] == 0.1


def _toy_dataset() -> Dataset:
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (200, 2))
    Xt = rng.uniform(-3, 3, (50, 2))

    def f(x):
        return (np.sin(x[:, 0]) + 0.5 * x[:, 1])[:, None]

    return Dataset("toy", X, f(X) + 0.05 * rng.standard_normal((200, 1)), Xt, f(Xt))


def test_a_checkpoint_from_other_code_is_refitted_not_failed_forever(tmp_path):
    from _paper_common import checkpointed_fit_and_score, make_estimator

    ds = _toy_dataset()
    cfg = {"n_em_iter": 2}
    directory = tmp_path / "ckpt"
    whole = checkpointed_fit_and_score(make_estimator("dtc-me", 10, 0, cfg), ds, 0, ds,
                                       directory, resume=False)
    # the log as other code (an earlier commit) left it: another source digest
    fit_json = directory / "fit.json"
    stored = json.loads(fit_json.read_text())
    fit_json.write_text(json.dumps(dict(stored, code="0" * 64)))
    row = checkpointed_fit_and_score(make_estimator("dtc-me", 10, 0, cfg), ds, 0, ds,
                                     directory, resume=True)
    assert row["nmse"] == whole["nmse"] and not row["resumed"]
    assert "another fit" in row["checkpoint_discarded"]
    # the directory now holds this code's log: the next resume replays it
    again = checkpointed_fit_and_score(make_estimator("dtc-me", 10, 0, cfg), ds, 0, ds,
                                       directory, resume=True)
    assert again["resumed"] and again["nmse"] == whole["nmse"]


@pytest.mark.data
@needs_data
def test_fig3_resume_retries_a_failed_fit_and_refuses_other_settings(tmp_path):
    fig3 = _load("paper_fig3")
    args = ["--tiny", "--methods", "exact", "--out", str(tmp_path)]
    fig3.main(args)
    (row,) = _rows(tmp_path / "fig3.csv")
    assert row["status"] == "ok"
    failed = dict(row, status="error: MemoryError", nmse="", nmse_dedup="")
    with (tmp_path / "fig3.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        w.writeheader()
        w.writerow(failed)
    fig3.main(args + ["--resume"])
    rows = _rows(tmp_path / "fig3.csv")
    assert [r["status"] for r in rows] == ["error: MemoryError", "ok"]
    assert rows[1]["nmse"] == row["nmse"]
    meta = json.loads((tmp_path / "fig3.json").read_text())
    assert meta["machine"]["code_version"] and len(meta["rows"]) == 1
    fig3.main(args + ["--resume"])  # nothing left to do
    assert len(_rows(tmp_path / "fig3.csv")) == 2
    with pytest.raises(SystemExit, match="another configuration"):
        fig3.main(args + ["--resume", "--batch-size", "2"])


def test_fig2_table_lists_only_failures_that_were_not_retried():
    tables = _load("results_tables")
    rows = [
        {"method": "dtc-random", "m": 200.0, "seed": 0.0, "nmse": "", "nmse_dedup": "",
         "fit_time": "", "status": "error: MemoryError"},
        {"method": "dtc-random", "m": 200.0, "seed": 0.0, "nmse": 0.01, "nmse_dedup": 0.011,
         "fit_time": 3.0, "status": "ok"},
        {"method": "dtc-random", "m": 200.0, "seed": 1.0, "nmse": 0.03, "nmse_dedup": 0.031,
         "fit_time": 5.0, "status": "ok"},
        {"method": "dtc-random", "m": 200.0, "seed": 1.0, "nmse": 0.03, "nmse_dedup": 0.031,
         "fit_time": 5.0, "status": "ok"},  # written twice: one run
        {"method": "fitc", "m": 500.0, "seed": 0.0, "status": "error: LinAlgError"},
        {"method": "dtc-me", "m": None, "seed": None, "status": None},  # a line cut by a kill
    ]
    table = tables.fig2_table(rows)
    assert "| dtc-random | 200 | 2 | 0.02 ± 0.01 |" in table  # population std
    assert "MemoryError" not in table
    assert "| fitc | 500 | failed | error: LinAlgError |" in table
    assert "| dtc-me | None | failed | no status |" in table


def test_fig2_ratio_table_divides_each_mean_by_the_reference_at_the_same_m():
    tables = _load("results_tables")
    rows = [
        {"method": "dtc-me", "m": 200.0, "seed": 0.0, "nmse": 0.02, "status": "ok"},
        {"method": "dtc-random", "m": 200.0, "seed": 0.0, "nmse": 0.03, "status": "ok"},
        {"method": "dtc-random", "m": 200.0, "seed": 1.0, "nmse": 0.05, "status": "ok"},
        {"method": "dtc-ig", "m": 400.0, "seed": 0.0, "nmse": 0.01, "status": "ok"},
        {"method": "dtc-me", "m": 400.0, "seed": 0.0, "nmse": 0.04, "status": "ok"},
        {"method": "dtc-ig", "m": 200.0, "seed": 0.0, "status": "error: LinAlgError"},
    ]
    table = tables.fig2_ratio_table(rows).splitlines()
    assert table[0] == "| m | dtc-me | dtc-ig | dtc-random |"  # the reference first
    assert table[2] == "| 200 | 0.02 | — | 0.04 ± 0.01, n = 2 (2.00) |"
    assert table[3] == "| 400 | 0.04 | 0.01 (0.25) | — |"


def _toy_sarcos(kind: str, root=None) -> Dataset:
    """Two outputs named as ``load_sarcos(kind)`` names its data set (no data files)."""
    rng = np.random.default_rng(1)
    X, Xt = rng.uniform(-3, 3, (120, 2)), rng.uniform(-3, 3, (40, 2))

    def f(x):
        return np.column_stack([np.sin(x[:, 0]) + 0.5 * x[:, 1], np.cos(x[:, 1])])

    return Dataset(f"sarcos-{kind}", X, f(X) + 0.05 * rng.standard_normal((120, 2)), Xt, f(Xt))


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_peers_resume_retries_failures_ends_a_cut_line_and_refuses_other_settings(
        tmp_path, monkeypatch):
    peers = _load("peers")
    monkeypatch.setattr(peers, "load_sarcos", _toy_sarcos)
    real_fit = peers.PEERS["sklearn-subset"]

    def out_of_memory(*args):
        raise MemoryError("toy")

    monkeypatch.setitem(peers.PEERS, "sklearn-subset", out_of_memory)
    monkeypatch.setitem(peers._IMPORTS, "gpflow-sgpr", "greedygp_no_such_module")
    args = ["--peers", "sklearn-subset", "gpflow-sgpr", "--datasets", "real", "--m", "10",
            "--steps", "3", "--subset", "40", "--n-train", "100", "--dofs", "0",
            "--out", str(tmp_path)]
    peers.main(args)
    (failed,) = _rows(tmp_path / "peers.csv")
    assert failed["status"] == "error: MemoryError: toy"
    monkeypatch.setitem(peers.PEERS, "sklearn-subset", real_fit)
    peers.main(args + ["--resume"])  # the failed fit is retried
    rows = _rows(tmp_path / "peers.csv")
    assert [r["status"] for r in rows] == ["error: MemoryError: toy", "ok"]
    assert float(rows[1]["nmse"]) < 1
    meta = json.loads((tmp_path / "peers.json").read_text())
    assert len(meta["sessions"]) == 2 and meta["machine"]["code_version"]
    assert "ModuleNotFoundError" in meta["machine"]["not_installed"]["gpflow-sgpr"]
    (row,) = meta["rows"]  # one row per fit: the retry replaced the failure
    assert row["status"] == "ok" and row["code_version"] == meta["machine"]["code_version"]
    peers.main(args + ["--resume"])  # nothing left to do
    assert len(_rows(tmp_path / "peers.csv")) == 2
    with (tmp_path / "peers.csv").open("a") as f:
        f.write("sarcos-real,1,sklearn-subset,40,3,0,0.0")  # a row cut by a kill
    peers.main(args + ["--resume", "--dofs", "0", "1"])  # not a result setting
    rows = _rows(tmp_path / "peers.csv")
    assert rows[2]["status"] is None  # the cut row, ended: no status
    assert (rows[3]["dof"], rows[3]["status"]) == ("1", "ok")
    with pytest.raises(SystemExit, match="another configuration"):
        peers.main(args + ["--resume", "--steps", "5"])


@pytest.mark.parametrize("script", ["paper_fig3", "peers", "ig_cs_anomaly"])
def test_a_negative_dof_is_refused_by_the_parser(script, capsys):
    # -1 used to fit the last joint silently and label it "DoF 0"
    module = load_benchmark(script)
    with pytest.raises(SystemExit):
        module.parse_args(["--dofs", "-1"])
    assert "negative" in capsys.readouterr().err
    assert load_benchmark("paper_fig2").parse_args(["--dof", "0"]).dof == 0


def test_a_dof_the_data_set_lacks_is_refused_before_any_fit():
    # DoF 7 of a 7-output set used to fail with an IndexError after the data were loaded
    common = load_benchmark("_common")
    common.check_dofs([0, 6], 7, "sarcos-real")
    with pytest.raises(SystemExit, match="DoF 7, 9: sarcos-real has 7 outputs"):
        common.check_dofs([0, 7, 9], 7, "sarcos-real")
    with pytest.raises(SystemExit, match="DoF 7"):
        common.check_dofs(7, 7, "sarcos-real")
