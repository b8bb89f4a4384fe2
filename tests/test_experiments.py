"""The paper experiments end to end on their tiny configurations (so they cannot rot).

They need the IAS SARCOS files; without them the tests skip and say where to put them.
"""

from __future__ import annotations

import json

import pytest
from benchmark_scripts import csv_rows, load_benchmark

from greedygp.datasets import DATA_ENV, data_root

pytestmark = [
    pytest.mark.data,
    pytest.mark.skipif(
        not (data_root() / "Sarcos_data.mat").is_file(),
        reason=f"IAS SARCOS data not found in {data_root()} (set ${DATA_ENV})",
    ),
]


_load = load_benchmark
_rows = csv_rows


def test_fig2_tiny(tmp_path):
    out = _load("paper_fig2").main(["--tiny", "--out", str(tmp_path)])
    rows = _rows(out / "fig2.csv")
    assert {r["method"] for r in rows} == {"dtc-me", "dtc-random", "dtc-sb", "fitc"}
    assert all(r["status"] == "ok" for r in rows), rows
    assert all(0 < float(r["nmse"]) < 1 for r in rows)
    assert (out / "fig2.png").stat().st_size > 0
    meta = json.loads((out / "fig2.json").read_text())
    assert meta["machine"]["cpu_count"] >= 1 and len(meta["rows"]) == len(rows)


def test_fig3_tiny(tmp_path):
    out = _load("paper_fig3").main(["--tiny", "--out", str(tmp_path)])
    rows = _rows(out / "fig3.csv")
    assert {r["method"] for r in rows} == {"dtc-me", "fitc", "exact", "dtc-random"}
    assert all(r["status"] == "ok" for r in rows), rows
    assert all(float(r["nmse_dedup"]) > 0 for r in rows)
    assert (out / "fig3.png").stat().st_size > 0


def test_fig3_exact_with_dtc_hyperparameters_tiny(tmp_path):
    out = _load("paper_fig3").main(
        ["--tiny", "--methods", "exact-dtc-hyp", "--dofs", "0", "--out", str(tmp_path)]
    )
    (row,) = _rows(out / "fig3.csv")
    assert row["method"] == "exact-dtc-hyp" and row["status"] == "ok", row
    assert 0 < float(row["nmse"]) < 1


def test_peers_tiny_records_what_is_installed(tmp_path):
    out = _load("peers").main(["--tiny", "--peers", "sklearn-subset", "--out", str(tmp_path)])
    rows = _rows(out / "peers.csv")
    assert len(rows) == 1 and rows[0]["status"] == "ok" and float(rows[0]["nmse"]) < 1
    # resuming skips what is done
    _load("peers").main(["--tiny", "--peers", "sklearn-subset", "--resume", "--out",
                         str(tmp_path)])
    assert len(_rows(out / "peers.csv")) == 1
