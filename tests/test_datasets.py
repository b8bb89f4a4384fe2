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
    read_table,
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


def _fake(rng, n, d=21, k=7):
    """Inputs (n, d) and targets (n, k), by default in the IAS files' layout."""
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
    c = load_csv(tmp_path / "tr.csv", tmp_path / "te.csv", n_targets=7)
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


def test_nmse_per_column_against_its_definition():
    rng = np.random.default_rng(3)
    Y, P = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    by_hand = [np.mean((Y[:, j] - P[:, j]) ** 2) / np.var(Y[:, j]) for j in range(3)]
    np.testing.assert_allclose(nmse(Y, P), by_hand, rtol=1e-14)
    with pytest.raises(ValueError, match="shape mismatch"):
        nmse(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="constant column"):
        nmse(np.column_stack([Y[:, 0], np.ones(50)]), P[:, :2])
    with pytest.raises(ValueError, match="n > 0"):
        nmse(np.zeros((0, 2)), np.zeros((0, 2)))


def test_data_root_order_argument_then_env_then_checkout(tmp_path, monkeypatch):
    import greedygp.datasets as datasets

    monkeypatch.delenv(DATA_ENV, raising=False)
    checkout = datasets._source_checkout()
    if checkout is not None:  # a development install: ../shared/data beside the checkout
        assert data_root(collection="barrett_ias") == (
            checkout.parent / "shared" / "data" / "barrett_ias")
    assert data_root(tmp_path / "given") == tmp_path / "given"
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    assert data_root() == tmp_path
    (tmp_path / "barrett_ias").mkdir()  # one variable for both collections
    assert data_root(collection="barrett_ias") == tmp_path / "barrett_ias"
    assert data_root(collection="sarcos_lgp") == tmp_path
    assert data_root(tmp_path / "given") == tmp_path / "given"
    # an installed copy (not a source checkout) has no default: the error names all three
    monkeypatch.delenv(DATA_ENV)
    monkeypatch.setattr(datasets, "_source_checkout", lambda: None)
    with pytest.raises(DatasetNotFoundError) as info:
        data_root()
    message = str(info.value)
    assert "root=" in message and DATA_ENV in message and "../shared/data/sarcos_lgp" in message
    assert load_sarcos("real", root=_write_sarcos(tmp_path)).X_train.shape == (30, 21)


def _write_sarcos(folder):
    rng = np.random.default_rng(0)
    X, Y = _fake(rng, 30)
    savemat(folder / "Sarcos_data.mat", {"X_train": X, "Y_train": Y, "X_test": X[:5],
                                         "Y_test": Y[:5]})
    return folder


def test_read_table_reads_csv_npz_and_mat_alike(tmp_path):
    rng = np.random.default_rng(4)
    A = rng.normal(size=(12, 3))
    np.savetxt(tmp_path / "named.csv", A, delimiter=",", header="a,b,c", comments="")
    np.savetxt(tmp_path / "plain.csv", A, delimiter=",")
    np.savetxt(tmp_path / "tabs.txt", A, delimiter="\t")
    np.savez(tmp_path / "t.npz", A=A)
    savemat(tmp_path / "t.mat", {"A": A, "v": A[:, :1]})
    table, names = read_table(tmp_path / "named.csv")
    np.testing.assert_allclose(table, A, rtol=1e-15)
    assert names == ["a", "b", "c"]
    assert read_table(tmp_path / "plain.csv")[1] is None
    np.testing.assert_allclose(read_table(tmp_path / "tabs.txt", delimiter="\t")[0], A)
    np.testing.assert_array_equal(read_table(tmp_path / "t.npz")[0], A)
    np.testing.assert_array_equal(read_table(tmp_path / "t.mat", "A")[0], A)
    assert read_table(tmp_path / "t.mat", "v")[0].shape == (12, 1)
    with pytest.raises(ValueError, match="holds arrays"):
        read_table(tmp_path / "t.mat")
    with pytest.raises(ValueError, match="no array 'B'"):
        read_table(tmp_path / "t.npz", "B")
    with pytest.raises(DatasetNotFoundError, match="no such file"):
        read_table(tmp_path / "absent.csv")
    (tmp_path / "words.csv").write_text("a,b\n1,x\n")
    with pytest.raises(ValueError, match="not a numeric CSV table"):
        read_table(tmp_path / "words.csv")
    (tmp_path / "broken.mat").write_bytes(b"not a MAT file at all" * 10)
    with pytest.raises(ValueError, match="cannot read MAT file"):
        read_table(tmp_path / "broken.mat")



def test_read_table_text_as_spreadsheets_and_numpy_write_it(tmp_path):
    A = np.arange(12.0).reshape(4, 3) + 0.5
    rows = "".join(",".join(str(float(v)) for v in row) + "\n" for row in A)
    # a byte-order mark (Excel's "CSV UTF-8") before numbers: the old reader took
    # the first row for a header and dropped it, so predict lost a row silently
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + rows.encode())
    table, names = read_table(tmp_path / "bom.csv")
    np.testing.assert_array_equal(table, A)
    assert names is None
    # ... and before a header: the first name was stored as '\ufeffa'
    (tmp_path / "bomh.csv").write_bytes(b"\xef\xbb\xbfa,b,c\n" + rows.encode())
    assert read_table(tmp_path / "bomh.csv")[1] == ["a", "b", "c"]
    # quoted names, as csv writers quote them
    (tmp_path / "quoted.csv").write_text('"a","b, c","d"\n' + rows)
    assert read_table(tmp_path / "quoted.csv")[1] == ["a", "b, c", "d"]
    # comment lines are comments (np.loadtxt skips them), the header comes after
    (tmp_path / "comment.csv").write_text("# logged at 1 kHz\n\na,b,c\n" + rows)
    table, names = read_table(tmp_path / "comment.csv")
    np.testing.assert_array_equal(table, A)
    assert names == ["a", "b", "c"]
    np.savetxt(tmp_path / "savetxt.csv", A, delimiter=",", header="a,b,c")  # "# a,b,c"
    table, names = read_table(tmp_path / "savetxt.csv")
    np.testing.assert_array_equal(table, A)
    assert names is None
    # delimiter=None (np.loadtxt's any whitespace) keeps working with a header
    (tmp_path / "spaces.txt").write_text("a  b\tc\n" + rows.replace(",", "  "))
    table, names = read_table(tmp_path / "spaces.txt", delimiter=None)
    np.testing.assert_array_equal(table, A)
    assert names == ["a", "b", "c"]
    # a header of another width than the rows (the CLI died with an IndexError)
    for header in ("a,b", "a,b,c,d"):
        (tmp_path / "width.csv").write_text(header + "\n" + rows)
        with pytest.raises(ValueError, match=r"width.csv: the header row has \d names but the "
                           "rows have 3 columns"):
            read_table(tmp_path / "width.csv")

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


@pytest.mark.parametrize(
    "loader, name, shapes",
    [
        (load_sarcos, "Sarcos_data.mat", ((20, 7), (20, 7))),  # a position column dropped
        (load_sarcos, "Sarcos_data.mat", ((28, 7), (28, 7))),  # torques left in X as well
        (load_barrett, "Real_Barrett_data.mat", ((21, 6), (21, 6))),
    ],
)
def test_ias_loaders_refuse_another_column_layout(tmp_path, loader, name, shapes):
    """A file with other than 21 input and 7 torque columns was loaded silently (and
    a model fitted on 20 or 28 columns, or on 6 of the 7 joints, labelled as SARCOS)."""
    rng = np.random.default_rng(5)
    (d, k), (d_test, k_test) = shapes
    X, Y = _fake(rng, 30, d, k)
    Xt, Yt = _fake(rng, 10, d_test, k_test)
    savemat(tmp_path / name, {"X_train": X, "Y_train": Y, "X_test": Xt, "Y_test": Yt,
                              "X_hyper": X[:6], "Y_hyper": Y[:6]})
    with pytest.raises(ValueError, match=rf"{name}: X_train has {d} columns and Y_train {k}; "
                       "the IAS files have 21 .* and 7 "):
        loader("real", root=tmp_path)


def test_gpml_loader_needs_a_positive_number_of_inputs(tmp_path):
    rng = np.random.default_rng(6)
    savemat(tmp_path / "sarcos_inv.mat", {"sarcos_inv": rng.normal(size=(20, 28))})
    savemat(tmp_path / "sarcos_inv_test.mat", {"sarcos_inv_test": rng.normal(size=(5, 28))})
    # n_inputs=-7 gave the first 21 columns as inputs: the right split of this file only
    # by accident, and n_inputs=0 said that X_train 'has no rows'
    for bad in (-7, 0, 2.5, True):
        with pytest.raises(ValueError, match="n_inputs must be a positive integer"):
            load_gpml_sarcos(tmp_path, n_inputs=bad)
    assert load_gpml_sarcos(tmp_path, n_inputs=27).Y_train.shape == (20, 1)


def test_a_split_array_without_columns_is_named_as_such(tmp_path):
    rng = np.random.default_rng(7)
    X, Y = _fake(rng, 10)
    np.savez(tmp_path / "s.npz", X_train=X, Y_train=Y[:, :0], X_test=X, Y_test=Y[:, :0])
    with pytest.raises(ValueError, match=r"Y_train has no columns \(shape \(10, 0\)\)"):
        load_npz(tmp_path / "s.npz")  # it said 'has no rows'


def test_subsample_train_of_more_rows_than_there_are_warns(tmp_path):
    rng = np.random.default_rng(8)
    X, Y = _fake(rng, 30)
    savemat(tmp_path / "Sarcos_data.mat", {"X_train": X, "Y_train": Y, "X_test": X[:5],
                                           "Y_test": Y[:5]})
    ds = load_sarcos("real", root=tmp_path)
    # it returned the 30 rows silently: a run asked for 100 and reported as such had 30
    with pytest.warns(UserWarning, match=r"subsample_train\(100\): sarcos-real has only 30 "
                      "training rows; all of them are used"):
        assert ds.subsample_train(100) is ds
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ds.subsample_train(30) is ds  # exactly all rows: no warning
        sub = ds.subsample_train(12, seed=1)
    assert sub.X_train.shape == (12, 21) and sub.Y_train.shape == (12, 7)
    rows = [int(np.flatnonzero((X == r).all(1))[0]) for r in sub.X_train]
    assert rows == sorted(rows) and len(set(rows)) == 12
    np.testing.assert_array_equal(sub.Y_train, Y[rows])
    assert sub.X_train.dtype == np.float64 and sub.X_test is ds.X_test


def test_read_table_reads_npy_files(tmp_path):
    A = np.arange(12, dtype=np.int32).reshape(4, 3)
    np.save(tmp_path / "a.npy", A)
    np.save(tmp_path / "v.npy", A[:, 0])
    table, names = read_table(tmp_path / "a.npy")
    # an .npy was read as text: 'cannot read as text (utf-8 codec can't decode byte 0x93)'
    np.testing.assert_array_equal(table, A)
    assert table.dtype == np.float64 and names is None
    assert read_table(tmp_path / "v.npy")[0].shape == (4, 1)
    with pytest.raises(ValueError, match=r"a.npy: an NPY file holds one array \(key 'X'"):
        read_table(tmp_path / "a.npy", "X")
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match=r"cube.npy: the array has shape \(2, 2, 2\)"):
        read_table(tmp_path / "cube.npy")
    np.save(tmp_path / "words.npy", np.array(["a", "b"]))
    with pytest.raises(ValueError, match="words.npy: the array is not real numbers"):
        read_table(tmp_path / "words.npy")
    (tmp_path / "cut.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:100])
    with pytest.raises(ValueError, match="cut.npy: cannot read NPY file"):
        read_table(tmp_path / "cut.npy")
    np.savez(tmp_path / "zipped.npz", A=A)
    (tmp_path / "zipped.npy").write_bytes((tmp_path / "zipped.npz").read_bytes())
    with pytest.raises(ValueError, match="zipped.npy: is an NPZ archive, not an NPY file"):
        read_table(tmp_path / "zipped.npy")


@pytest.mark.parametrize(
    "content, message",
    [
        # numpy said "could not convert string '4;5;6' to float64 at row 0, column 1":
        # row 0 after the first line (taken for a header), columns from 1
        ("1;2;3\n4;5;6\n", r"line 2, column 0 \(counting lines from 1, columns from 0\): "
         "'4;5;6' is not a number; the columns seem to be separated by ';', but they are "
         "read as separated by ','"),
        ("a,b,c\n1,2,3\n4 5 6\n", "line 3, column 0 .*separated by spaces"),
        ("a,b,c\n1,2,3\n4,,6\n", r"line 3, column 1 \(counting lines .*\): an empty cell"),
        # numpy: "the number of columns changed from 3 to 2 at row 2; use `usecols` ..."
        ("# log\na,b,c\n1,2,3\n\n4,5\n", r"line 5 \(counting from 1\) has 2 columns, but line "
         "3, the first data line, has 3"),
    ],
)
def test_text_table_errors_name_the_line_of_the_file(tmp_path, content, message):
    (tmp_path / "t.csv").write_text(content)
    with pytest.raises(ValueError, match=f"t.csv: not a numeric CSV table \\({message}") as info:
        read_table(tmp_path / "t.csv")
    assert "usecols" not in str(info.value)


def test_a_binary_file_is_not_read_as_text(tmp_path):
    (tmp_path / "data.bin").write_bytes(b"\x93NUMPY\x01\x00" + bytes(range(256)))
    with pytest.raises(ValueError, match=r"data.bin: not a text table \(byte 0x93 at offset 0 "
                       r"is not UTF-8\); tables are read from UTF-8 text \(.csv, .txt\), .npy"):
        read_table(tmp_path / "data.bin")
    # the same far down a file (read by np.loadtxt, not by the header sniffing)
    (tmp_path / "late.csv").write_bytes(b"1,2\n" * 3 + b"3,\xff\n")
    with pytest.raises(ValueError, match=r"late.csv: not a text table \(byte 0xff"):
        read_table(tmp_path / "late.csv")


def test_root_is_read_like_the_variable_and_a_file_or_missing_folder_is_named(tmp_path):
    sarcos = tmp_path / "sarcos_lgp"
    sarcos.mkdir()
    _write_sarcos(sarcos)
    # the parent of the collections: $GREEDYGP_DATA found the subfolder, root= did not
    assert data_root(tmp_path) == sarcos
    assert load_sarcos("real", root=tmp_path).X_train.shape == (30, 21)
    # the file itself: it looked for .../Sarcos_data.mat/Sarcos_data.mat
    with pytest.raises(DatasetNotFoundError, match=r"root='.*Sarcos_data.mat' is a file; pass "
                       "the folder that holds the data files"):
        load_sarcos("real", root=sarcos / "Sarcos_data.mat")
    with pytest.raises(DatasetNotFoundError, match=r"data folder not found: .*nowhere does not "
                       "exist"):
        load_sarcos("real", root=tmp_path / "nowhere")
