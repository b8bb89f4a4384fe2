"""Shared helpers for the paper benchmarks: methods, timing, result files, machine info."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from greedygp import _machine
from greedygp.datasets import Dataset, nmse

#: DTC criteria whose result depends on the seed (random candidates or order)
RANDOM_METHODS = {"random", "sb", "fitc"}


def machine_info() -> dict[str, Any]:
    """CPU model, core count, memory, load, library versions and BLAS (for results files)."""
    return _machine.machine_info()


def print_machine(info: dict[str, Any]) -> None:
    print(_machine.machine_description(info), flush=True)


def code_version() -> str:
    """``git describe`` of the checkout that runs (``-dirty`` if it has local changes)."""
    try:
        return subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"], capture_output=True,
            text=True, timeout=10, cwd=Path(__file__).resolve().parent,
        ).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def check_resumable(out: Path, name: str, a: Any, settings: Iterable[str]) -> None:
    """Refuse to resume (``a.resume``) into ``<out>/<name>.json`` results that were
    produced with other values of ``settings`` (attributes of ``a``)."""
    meta_path = Path(out) / f"{name}.json"
    if not (a.resume and meta_path.is_file()):
        return
    old = json.loads(meta_path.read_text()).get("machine", {}).get("config", {})
    differ = {k: (old.get(k), getattr(a, k)) for k in settings
              if k in old and old.get(k) != getattr(a, k)}
    if differ:
        raise SystemExit(
            f"{out} holds results of another configuration ({differ}, old vs new); "
            "use another --out or the same settings"
        )


class ExactWithDTCHyperparameters:
    """Full GPR on all rows with the hyperparameters DTC+ME learned (Fig. 3 check).

    Separates the two things the paper's full-GP baseline mixes: exact prediction
    with all n points, and hyperparameters taken from a small subset. ``fit``
    fits the DTC model, then conditions an exact GP (``optimizer=None``) on every
    row with its ``hyperparameters_``; ``fit_time`` covers both.
    """

    def __init__(self, dtc, random_state=None) -> None:
        self.dtc = dtc
        self.random_state = random_state

    def fit(self, X, y):
        from greedygp.estimator import ExactGPRegressor

        hyp = self.dtc.fit(X, y).hyperparameters_[0]
        self.exact_ = ExactGPRegressor(
            optimizer=None, lengthscale=hyp["lengthscale"], signal_var=hyp["signal_var"],
            noise_var=hyp["noise_var"], keep_factor=False, random_state=self.random_state,
        ).fit(X, y)
        return self

    def predict(self, X):
        return self.exact_.predict(X)


#: methods that take SE-ARD hyperparameters fitted once per (data set, DoF) on a subset
SUBSET_HYPERPARAMETER_METHODS = {"rfrls", "lgp"}


def make_estimator(method: str, m: int, seed: int, cfg: dict[str, Any]):
    """The estimator for a method name.

    ``dtc-<criterion>`` -> SparseGPRegressor; ``fitc`` -> FITCRegressor;
    ``exact`` -> ExactGPRegressor (hyperparameters from a random subset, or
    ``cfg["hyp"]`` when given); ``exact-dtc-hyp`` -> ExactWithDTCHyperparameters;
    ``nusvr`` -> NuSVRRegressor; ``rfrls`` -> RandomFourierRLS with ``D = m``;
    ``lgp`` -> LocalGPRegressor. ``cfg`` carries ``n_em_iter``, ``fitc_steps``,
    ``fitc_opt_samples``, ``exact_subset``, ``n_candidates``, ``m_step_max_samples``,
    ``batch_size``, ``hyp`` (a dict ``lengthscale, signal_var, noise_var`` in data
    units, required by ``rfrls`` and ``lgp``), ``lgp_threshold``, ``lgp_max_size``,
    ``lgp_predict_models``, ``svr_cv_samples``, ``svr_max_train``.
    """
    if method in ("nusvr", "rfrls", "lgp"):
        from greedygp import baselines

        if method == "nusvr":
            return baselines.NuSVRRegressor(
                n_cv_samples=cfg.get("svr_cv_samples", 2000),
                max_train_samples=cfg.get("svr_max_train"), random_state=seed,
            )
        hyp = cfg["hyp"]
        if method == "rfrls":
            return baselines.RandomFourierRLS(n_features=m, random_state=seed, **hyp)
        return baselines.LocalGPRegressor(
            generation_threshold=cfg.get("lgp_threshold", 0.5),
            max_local_size=cfg.get("lgp_max_size", 1000),
            n_predict_models=cfg.get("lgp_predict_models", 4), random_state=seed, **hyp,
        )
    if method.startswith("dtc-"):
        from greedygp import SparseGPRegressor

        return SparseGPRegressor(
            n_active=m, criterion=method[4:], n_em_iter=cfg.get("n_em_iter", 10),
            n_candidates=cfg.get("n_candidates", 59), batch_size=cfg.get("batch_size", 1),
            optimize_max_samples=cfg.get("m_step_max_samples"), random_state=seed,
        )
    if method == "fitc":
        from greedygp.estimator import FITCRegressor

        return FITCRegressor(
            n_active=m, n_steps=cfg.get("fitc_steps"),
            optimize_max_samples=cfg.get("fitc_opt_samples"), random_state=seed,
        )
    if method == "exact-dtc-hyp":
        return ExactWithDTCHyperparameters(
            make_estimator("dtc-me", m, seed, cfg), random_state=seed
        )
    if method == "exact":
        from greedygp.estimator import ExactGPRegressor

        if cfg.get("hyp") is not None:  # hyperparameters fitted elsewhere (X_hyper)
            return ExactGPRegressor(optimizer=None, keep_factor=False, random_state=seed,
                                    **cfg["hyp"])
        return ExactGPRegressor(
            optimize_max_samples=cfg.get("exact_subset", 2000), keep_factor=False, random_state=seed
        )
    raise ValueError(f"unknown method {method!r}")


def fit_and_score(est, ds: Dataset, dof: int, dedup: Dataset) -> dict[str, float]:
    """Fit on one output column; NMSE on the published and the de-duplicated test set."""
    t0 = time.perf_counter()
    est.fit(ds.X_train, ds.Y_train[:, dof])
    fit_time = time.perf_counter() - t0
    t1 = time.perf_counter()
    pred = est.predict(ds.X_test)
    predict_time = time.perf_counter() - t1
    pred_d = est.predict(dedup.X_test)
    return {
        "fit_time": fit_time,
        "predict_time": predict_time,
        "nmse": float(nmse(ds.Y_test[:, dof], pred)),
        "nmse_dedup": float(nmse(dedup.Y_test[:, dof], pred_d)),
    }


def checkpointed_models(est) -> list:
    """The estimators inside ``est`` that take ``checkpoint=`` (greedygp's DTC and FITC)."""
    inner = getattr(est, "dtc", est)  # ExactWithDTCHyperparameters fits a DTC model first
    return [inner] if "checkpoint" in getattr(inner, "get_params", dict)() else []


def checkpointed_fit_and_score(est, ds: Dataset, dof: int, dedup: Dataset, directory: Path,
                               resume: bool) -> dict[str, Any]:
    """:func:`fit_and_score` with the fit's evaluations logged in ``directory``.

    With ``resume`` a fit interrupted earlier continues from its evaluation log and
    returns the row the uninterrupted fit returns; without, an old log there is removed
    first. ``fit_time`` is then this session's seconds plus the seconds the replayed
    evaluations took in the sessions before (the uninterrupted fit's time, less the
    selections and rebuilds an interrupted session lost); the row also says
    ``resumed``, ``session_fit_time``, ``replayed_evaluations`` and
    ``replayed_seconds``. Remove ``directory`` (:func:`remove_checkpoint`) once the
    row is written. A log the fit cannot replay (written by other code or for another
    fit, or corrupt) is removed and the fit starts afresh; the row then says
    ``checkpoint_discarded``. Estimators without ``checkpoint`` run as
    :func:`fit_and_score`.
    """
    import shutil

    models = checkpointed_models(est)
    if not models:
        return fit_and_score(est, ds, dof, dedup)
    from greedygp.checkpoint import CheckpointBusyError, CheckpointError

    directory = Path(directory)
    if not resume and directory.exists():
        shutil.rmtree(directory)
    models[0].set_params(checkpoint=str(directory))
    discarded = None
    try:
        row = fit_and_score(est, ds, dof, dedup)
    except CheckpointBusyError:
        raise
    except CheckpointError as exc:
        # a log this fit cannot replay (written by other code or for another fit, or
        # corrupt) would fail the fit in every later session: start it afresh instead
        if not directory.exists():
            raise
        discarded = f"{exc}"[:200]
        shutil.rmtree(directory)
        row = fit_and_score(est, ds, dof, dedup)
    stats = models[0].checkpoint_stats_
    replayed = sum(s["replayed"] for s in stats)
    replayed_seconds = sum(s["replayed_seconds"] for s in stats)
    row.update(resumed=replayed > 0, session_fit_time=row["fit_time"],
               replayed_evaluations=replayed, replayed_seconds=replayed_seconds)
    if discarded is not None:
        row["checkpoint_discarded"] = discarded
    row["fit_time"] += replayed_seconds
    return row


def fit_and_record(w: ResultWriter, row: dict[str, Any], fit: Callable[[], dict[str, Any]],
                   checkpoint: Path | None, label: str) -> dict[str, Any]:
    """Run one fit, append its row to ``w`` and print one line; returns the row.

    ``fit()`` returns the row's measured fields (:func:`checkpointed_fit_and_score`); a
    failure becomes the row's ``status`` (``"error: ..."``) and the run goes on. A
    finished fit's ``checkpoint`` directory is removed once its row is written (``None``:
    the fit keeps no checkpoint, as the peers' do not).
    """
    from tqdm import tqdm

    try:
        row.update(fit(), status="ok")
    except Exception as exc:  # publish failures as rows, keep going
        row.update(status=f"error: {type(exc).__name__}: {exc}"[:200])
    w.add(row)
    if row["status"] == "ok" and checkpoint is not None:
        remove_checkpoint(checkpoint)
    tqdm.write(f"{label}: " + (
        f"NMSE {row['nmse']:.4f} (dedup {row['nmse_dedup']:.4f}), {row['fit_time']:.1f} s"
        if row["status"] == "ok" else row["status"]))
    return row


def remove_checkpoint(directory: Path) -> None:
    """Delete a finished fit's checkpoint directory (a FITC m = 2000 log holds ~220 MB)."""
    import shutil

    shutil.rmtree(directory, ignore_errors=True)


@contextmanager
def job_claim(path: Path) -> Iterator[bool]:
    """Hold an exclusive, non-blocking ``flock`` on ``path`` for one job; yields whether
    this process got it.

    Several processes working through one job list (the same ``--out``) each claim a job
    before they run it and skip the jobs another process holds. The lock goes with the
    process: a killed worker leaves no stale claim (the empty lock file stays).
    """
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _key_value(v: Any) -> Any:
    """A key field as read from the CSV (``"200"`` and ``200`` are the same key)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


class ResultWriter:
    """Appends rows to ``<out>/<name>.csv`` as they come (a partial run is still usable)
    and writes ``<out>/<name>.json`` with the machine info and all rows at the end.

    With ``key`` (the fields that name a job), several processes may write to the same
    ``out`` at once (each claiming its jobs with :func:`job_claim`): :meth:`refresh`
    reads the rows the others appended, and the JSON keeps every process's rows, each
    with the extra fields its own process recorded.

    The JSON's ``machine`` is the latest session's; ``sessions`` lists every session's
    (a resumed run keeps the earlier ones), and each row records the ``session``
    (``date_utc``) and ``code_version`` of the process that wrote it. Without
    ``resume`` the CSV and the JSON start empty. With ``resume``, a last CSV line cut
    short by a kill is ended first, so the next row starts on a line of its own.
    """

    def __init__(self, out: Path, name: str, info: dict[str, Any], fields: list[str],
                 resume: bool = False, key: tuple[str, ...] | None = None):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.out / f"{name}.csv"
        self.json_path = self.out / f"{name}.json"
        self.info = info
        self.fields = fields
        self.key = key
        self.rows: list[dict[str, Any]] = []
        self._own: dict[tuple, dict[str, Any]] = {}
        self._previous_sessions: list[dict[str, Any]] = []
        self._previous_rows: list[dict[str, Any]] = []
        if resume and self.csv_path.is_file():
            # a run killed in mid-write can leave a line without its newline
            if not self.csv_path.read_bytes().endswith(b"\n"):
                with self.csv_path.open("a", newline="") as f:
                    f.write("\r\n")
            self.rows = read_csv(self.csv_path)
            self._previous_sessions, self._previous_rows = self._read_json()
        else:
            with self.csv_path.open("w", newline="") as f:
                csv.DictWriter(f, fieldnames=fields).writeheader()
            if self.json_path.is_file():  # a fresh run: no rows or sessions of the old one
                self.json_path.unlink()

    def _read_json(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """The sessions and rows of the JSON there is (none if missing or unreadable)."""
        try:
            old = json.loads(self.json_path.read_text())
            sessions = old.get("sessions") or ([old["machine"]] if "machine" in old else [])
            return list(sessions), list(old.get("rows", []))
        except (OSError, ValueError, AttributeError, TypeError):
            return [], []

    def _sessions(self, previous: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """``previous`` sessions and this one, each once."""
        out, seen = [], set()
        for info in [*previous, self.info]:
            tag = json.dumps(info, sort_keys=True, default=str)
            if tag not in seen:
                seen.add(tag)
                out.append(json.loads(tag))
        return out

    def _agrees(self, a: dict[str, Any], b: dict[str, Any]) -> bool:
        """Whether two rows hold the same CSV fields (a JSON row and the CSV's)."""
        def value(v: Any) -> Any:
            return "" if v is None else _key_value(v)  # the CSV writes None as ""

        return all(value(a.get(f)) == value(b.get(f)) for f in self.fields)

    def _row_key(self, row: dict[str, Any]) -> tuple:
        assert self.key is not None
        return tuple(_key_value(row.get(k)) for k in self.key)

    def _merged(self, *sources: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
        """Rows of all ``sources`` by key, a later source's row replacing an earlier's."""
        merged: dict[tuple, dict[str, Any]] = {}
        for rows in sources:
            for r in rows:
                merged[self._row_key(r)] = r
        return list(merged.values())

    def refresh(self) -> None:
        """Re-read the CSV, for the rows other processes appended (needs ``key``)."""
        if self.key is None:
            raise ValueError("refresh needs the key fields (ResultWriter(key=...))")
        self.rows = self._merged(read_csv(self.csv_path), self._own.values())

    def done(self, **key: Any) -> bool:
        return any(all(_key_value(r.get(k)) == _key_value(v) for k, v in key.items())
                   for r in self.rows)

    def add(self, row: dict[str, Any]) -> None:
        row.setdefault("session", self.info.get("date_utc"))
        row.setdefault("code_version", self.info.get("code_version"))
        self.rows.append(row)
        if self.key is not None:
            self._own[self._row_key(row)] = row
        with self.csv_path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)
        self.flush_json()

    def flush_json(self) -> None:
        if self.key is None:
            # the rows read back from the CSV, with the extras an earlier session's JSON
            # recorded for them
            previous = list(self._previous_rows)
            rows = []
            for r in self.rows:
                match = next((i for i, p in enumerate(previous) if self._agrees(p, r)), None)
                rows.append(r if match is None else previous.pop(match))
            self.json_path.write_text(json.dumps(
                {"machine": self.info, "sessions": self._sessions(self._previous_sessions),
                 "rows": rows}, indent=1, default=float))
            return
        import fcntl

        # one writer at a time; the CSV's rows, each replaced by the JSON's row for it
        # where the two agree (the extras of the process that wrote it), then this
        # process's own; a JSON row the CSV does not hold is not kept
        with self.json_path.with_suffix(".lock").open("a") as lock:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
            sessions, previous = self._read_json()
            known = {self._row_key(r): r for r in previous}
            rows = []
            for r in self._merged(read_csv(self.csv_path)):
                p = known.get(self._row_key(r))
                rows.append(p if p is not None and self._agrees(p, r) else r)
            rows = self._merged(rows, self._own.values())
            tmp = self.json_path.with_suffix(f".json.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"machine": self.info, "sessions": self._sessions(sessions),
                                       "rows": rows}, indent=1, default=float))
            os.replace(tmp, self.json_path)


def read_csv(path: Path) -> list[dict[str, Any]]:
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            try:
                r[k] = float(v) if k not in ("method", "dataset", "peer", "status") else v
            except (TypeError, ValueError):
                pass
    return rows


def group_stats(rows: Iterable[dict[str, Any]], keys: tuple[str, ...], value: str):
    """``{key tuple: (mean, std, count)}`` of ``value`` over the rows."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        v = r.get(value)
        if isinstance(v, float) and np.isfinite(v):
            groups.setdefault(tuple(r[k] for k in keys), []).append(v)
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in groups.items()}
