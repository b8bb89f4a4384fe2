"""Data loaders: the real IAS files (skipped when absent) and synthetic files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.io import savemat

from greedygp.datasets import (
    DATA_ENV,
    DatasetNotFoundError,
    data_root,
    deduplicate_test,
    duplicate_mask,
    load_barrett,
    load_csv,
    load_gpml_sarcos,
    load_npz,
    load_sarcos,
    nmse,
)

_HAVE_DATA = (data_root() / "Sarcos_data.mat").is_file()
needs_data = pytest.mark.skipif(
    not _HAVE_DATA, reason=f"IAS SARCOS data not found in {data_root()} (set ${DATA_ENV})"
)


@pytest.mark.data
@needs_data
@pytest.mark.parametrize(
    "kind, n, n_test, n_dup", [("real", 13922, 5569, 2785), ("sl", 14904, 5520, 4968)]
)
def test_ias_files(kind, n, n_test, n_dup):
    ds = load_sarcos(kind)
    assert ds.X_train.shape == (n, 21) and ds.Y_train.shape == (n, 7)
    assert ds.X_test.shape == (n_test, 21) and ds.Y_test.shape == (n_test, 7)
    assert duplicate_mask(ds.X_train, ds.X_test).sum() == n_dup
    dd = ds.deduplicated()
    assert dd.X_test.shape[0] == n_test - n_dup
    assert not duplicate_mask(ds.X_train, dd.X_test).any()


def test_missing_file_says_where_to_get_it(tmp_path, monkeypatch):
    with pytest.raises(DatasetNotFoundError, match="GREEDYGP_DATA"):
        load_sarcos("real", root=tmp_path)
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    assert data_root() == tmp_path
    with pytest.raises(DatasetNotFoundError, match="gaussianprocess.org"):
        load_gpml_sarcos()
    with pytest.raises(ValueError, match="kind"):
        load_sarcos("wam", root=tmp_path)


def _fake(rng, n, d=4, k=2):
    return rng.normal(size=(n, d)), rng.normal(size=(n, k))


def test_synthetic_mat_npz_csv(tmp_path):
    rng = np.random.default_rng(0)
    X, Y = _fake(rng, 30)
    Xt, Yt = _fake(rng, 10)
    Xt[:4] = X[[3, 5, 7, 9]]  # 4 duplicates
    savemat(tmp_path / "Sarcos_data.mat", {"X_train": X, "Y_train": Y, "X_test": Xt,
                                           "Y_test": Yt})
    ds = load_sarcos("real", root=tmp_path)
    np.testing.assert_array_equal(ds.X_train, X)
    assert ds.deduplicated().X_test.shape[0] == 6
    np.savez(tmp_path / "s.npz", X_train=X, Y_train=Y, X_test=Xt, Y_test=Yt)
    np.testing.assert_array_equal(load_npz(tmp_path / "s.npz").Y_test, Yt)
    np.savetxt(tmp_path / "tr.csv", np.hstack([X, Y]), delimiter=",", header="a,b,c,d,y1,y2")
    np.savetxt(tmp_path / "te.csv", np.hstack([Xt, Yt]), delimiter=",")
    c = load_csv(tmp_path / "tr.csv", tmp_path / "te.csv", n_targets=2)
    np.testing.assert_allclose(c.X_train, X)
    np.testing.assert_allclose(c.Y_test, Yt)
    # GPML layout: 21 inputs then 7 torques in one matrix per file
    A, B = rng.normal(size=(20, 28)), rng.normal(size=(5, 28))
    savemat(tmp_path / "sarcos_inv.mat", {"sarcos_inv": A})
    savemat(tmp_path / "sarcos_inv_test.mat", {"sarcos_inv_test": B})
    g = load_gpml_sarcos(tmp_path)
    assert g.X_train.shape == (20, 21) and g.Y_train.shape == (20, 7)
    np.testing.assert_array_equal(g.Y_test, B[:, 21:])


def test_bad_files(tmp_path):
    rng = np.random.default_rng(1)
    X, Y = _fake(rng, 10)
    X[0, 0] = np.nan
    np.savez(tmp_path / "bad.npz", X_train=X, Y_train=Y, X_test=X, Y_test=Y)
    with pytest.raises(ValueError, match="NaN"):
        load_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", X_train=X, Y_train=Y[:5], X_test=X, Y_test=Y)
    with pytest.raises(ValueError, match="inconsistent"):
        load_npz(tmp_path / "short.npz")
    np.savez(tmp_path / "missing.npz", X_train=X)
    with pytest.raises(ValueError, match="missing"):
        load_npz(tmp_path / "missing.npz")


def test_dedup_and_nmse():
    Xtr = np.array([[0.0, 1.0], [2.0, 3.0]])
    Xte = np.array([[-0.0, 1.0], [2.0, 3.0000001], [2.0, 3.0]])
    assert duplicate_mask(Xtr, Xte).tolist() == [True, False, True]
    Xd, Yd = deduplicate_test(Xtr, Xte, np.arange(3.0))
    assert Yd.tolist() == [1.0]
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert nmse(y, y) == 0.0
    assert nmse(y, np.full(4, y.mean())) == pytest.approx(1.0)


_HAVE_BARRETT = (data_root(collection="barrett_ias") / "Real_Barrett_data.mat").is_file()


@pytest.mark.data
@pytest.mark.skipif(not _HAVE_BARRETT, reason="IAS Barrett data not found in "
                    f"{data_root(collection='barrett_ias')} (set ${DATA_ENV})")
@pytest.mark.parametrize("kind", ["real", "sl"])
def test_barrett_files(kind):
    ds = load_barrett(kind)
    assert ds.name == f"barrett-{kind}"
    assert ds.X_train.shape == (12000, 21) and ds.Y_train.shape == (12000, 7)
    assert ds.X_test.shape == (3000, 21) and ds.Y_test.shape == (3000, 7)
    assert ds.X_hyper.shape == (1200, 21) and ds.Y_hyper.shape == (1200, 7)
    assert not duplicate_mask(ds.X_train, ds.X_test).any()  # DESIGN §6: none shared


def test_barrett_synthetic_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    X, Y = _fake(rng, 30)
    Xt, Yt = _fake(rng, 10)
    Xh, Yh = X[:6], Y[:6]
    savemat(tmp_path / "SL_Barrett_data.mat", {"X_train": X, "Y_train": Y, "X_test": Xt,
                                               "Y_test": Yt, "X_hyper": Xh, "Y_hyper": Yh})
    ds = load_barrett("sl", root=tmp_path)
    np.testing.assert_array_equal(ds.X_hyper, Xh)
    np.testing.assert_array_equal(ds.Y_hyper, Yh)
    np.testing.assert_array_equal(ds.Y_test, Yt)
    # the hyperparameter rows survive the training-set operations
    assert ds.subsample_train(10).X_hyper is ds.X_hyper
    assert ds.deduplicated().Y_hyper is ds.Y_hyper
    savemat(tmp_path / "Real_Barrett_data.mat", {"X_train": X, "Y_train": Y, "X_test": Xt,
                                                 "Y_test": Yt})
    with pytest.raises(ValueError, match="X_hyper"):
        load_barrett("real", root=tmp_path)
    savemat(tmp_path / "Real_Barrett_data.mat", {"X_train": X, "Y_train": Y, "X_test": Xt,
                                                 "Y_test": Yt, "X_hyper": Xh[:, :3],
                                                 "Y_hyper": Yh})
    with pytest.raises(ValueError, match="columns"):
        load_barrett("real", root=tmp_path)
    with pytest.raises(ValueError, match="kind"):
        load_barrett("wam", root=tmp_path)
    with pytest.raises(DatasetNotFoundError, match="Real_Barrett_data"):
        load_barrett("real", root=tmp_path / "nowhere")
