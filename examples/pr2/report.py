"""Markdown tables from a finished run's CSV files (used for docs/robot.md).

Usage::

    python -m examples.pr2.report results/pr2 > /tmp/tables.md
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def report(out: Path) -> str:
    """Markdown with the learning, RMSE, feed-forward share, latency and compliance tables.

    Parameters
    ----------
    out : Path
        Folder written by ``python -m examples.pr2.run``.

    Returns
    -------
    str
    """
    out = Path(out)
    if not (out / "summary.json").exists():
        raise FileNotFoundError(f"{out} has no summary.json: run examples.pr2.run first")
    summary = json.loads((out / "summary.json").read_text())
    parts = ["## Run", "", "```", json.dumps(summary["args"], indent=1), "```", "",
             "## Machine", "", "```", json.dumps(summary["machine"], indent=1), "```", ""]
    learn = _rows(out / "learning.csv")
    models = list(dict.fromkeys(r["model"] for r in learn))
    by = {(r["model"], r["joint"]): r for r in learn}
    joints = list(dict.fromkeys(r["joint"] for r in learn))
    first = learn[0]
    sensing = summary.get("sensing")
    parts += ["## Learning", "",
              f"n train = {first['n_train']}, m = {first['n_active']}, "
              f"{first['n_em_iter']} EM steps. NMSE on the held-out set, two ways: the model "
              "evaluated on the *measured* test inputs against the *logged* torques (what a "
              "real robot can check), and on the *true* test states against the *true* "
              "torques (how well it learned the inverse dynamics).", ""]
    if sensing is not None:
        parts += ["Sensing model: `" + json.dumps(sensing, sort_keys=True) + "`", ""]
    header = ["joint"]
    for m in models:
        label = {"measured": "learned from measurements", "truth": "learned from truth",
                 "measured_prior": "rigid-body prior mean + GP from measurements",
                 "truth_prior": "rigid-body prior mean + GP from truth",
                 "nominal": "nominal rigid body"}.get(m, m)
        if m != "nominal":
            header.append(f"train time (s), {label}")
        header += [f"NMSE vs measured, {label}", f"NMSE vs truth, {label}"]
    rows = []
    for j in joints:
        row = [j]
        for m in models:
            r = by[(m, j)]
            if m != "nominal":
                row.append(f"{float(r['fit_time_s']):.1f}")
            row += [f"{float(r['nmse_vs_measured']):.4f}", f"{float(r['nmse_vs_truth']):.4f}"]
        rows.append(row)
    parts += [_table(header, rows), ""]
    rm = _rows(out / "rmse.csv")
    parts += ["## Task-space RMSE (mm)", "", _table(
        ["trajectory", "rate (Hz)", "controller", "x", "y", "z", "norm"],
        [[r["trajectory"], f"{float(r['rate_hz']):g}", r["controller"],
          *(f"{1e3 * float(r[k]):.2f}" for k in ("rmse_x_m", "rmse_y_m", "rmse_z_m",
                                                   "rmse_norm_m"))] for r in rm]), ""]
    sh = _rows(out / "ff_share.csv")
    joints = [k for k in sh[0] if k not in ("trajectory", "rate_hz", "controller")]
    parts += ["## Feed-forward share of total torque (%)", "", _table(
        ["trajectory", "rate (Hz)", "controller", *joints],
        [[r["trajectory"], f"{float(r['rate_hz']):g}", r["controller"],
          *(f"{float(r[j]):.0f}" for j in joints)]
         for r in sh if r["controller"] not in ("pd_low", "pd_high")]), ""]
    lat = _rows(out / "latency.csv")
    parts += ["## 7-joint prediction latency in the loop (ms)", "", _table(
        ["rate (Hz)", "backend", "cycles", "mean", "median", "p99", "max"],
        [[f"{float(r['rate_hz']):g}", r["backend"], r["cycles"],
          *(f"{float(r[k]):.4f}" for k in ("mean_ms", "median_ms", "p99_ms", "max_ms"))]
         for r in lat]), ""]
    comp = _rows(out / "compliance.csv")
    pk = [k for k in comp[0] if k.startswith("peak_tau_") and k != "peak_tau_no_push"]
    ex = [k for k in comp[0] if k.startswith("extra_tau_")]
    parts += ["## Push at the tool", "", "Peak joint torque during the push (Nm):", "", _table(
        ["trajectory", "rate (Hz)", "controller", "deflection (mm)", "stiffness (N/mm)",
         *(k.removeprefix("peak_tau_") for k in pk)],
        [[r["trajectory"], f"{float(r['rate_hz']):g}", r["controller"],
          f"{1e3 * float(r['max_deflection_m']):.1f}",
          f"{float(r['stiffness_n_per_m']) / 1e3:.3f}",
          *(f"{float(r[k]):.1f}" for k in pk)] for r in comp]), ""]
    if ex:
        parts += ["Torque the push adds (max |tau_push - tau_no_push|, Nm):", "", _table(
            ["trajectory", "rate (Hz)", "controller", *(k.removeprefix("extra_tau_") for k in ex)],
            [[r["trajectory"], f"{float(r['rate_hz']):g}", r["controller"],
              *(f"{float(r[k]):.1f}" for k in ex)] for r in comp]), ""]
    return "\n".join(parts)


if __name__ == "__main__":
    print(report(Path(sys.argv[1] if len(sys.argv) > 1 else "results/pr2")))
