"""The example scripts' shared ``--out`` check (examples/pr2/options.py) in each parser
that takes ``--out`` (examples/demo.py, examples/pr2/run.py, examples/pr2/payload.py).

Skipped when the optional ``robot`` extra (mujoco, example-robot-data) is absent.
"""

from __future__ import annotations

import importlib

import pytest
from pr2_available import require_pr2

require_pr2()

PARSERS = ["examples.demo", "examples.pr2.run", "examples.pr2.payload"]


def _bad_out(tmp_path, case: str):
    """An ``--out`` the parsers must refuse, and what the message must say."""
    (tmp_path / "file").write_text("")
    if case == "file":
        return tmp_path / "file", "--out {} is a file, not a folder"
    if case == "under a file":
        return tmp_path / "file" / "sub", "--out {}: " + str(tmp_path / "file") + " is a file"
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    return tmp_path / "link" / "sub", "symbolic link to " + str(tmp_path / "nowhere")


@pytest.mark.parametrize("case", ["file", "under a file", "broken link"])
@pytest.mark.parametrize("module", PARSERS)
def test_an_out_that_cannot_be_a_folder_is_refused_by_the_parser(module, case, tmp_path,
                                                                   capsys):
    # a folder under a file, or under a link to nothing, passed the parsers' old check
    # (exists() and not is_dir()) and failed at mkdir after the collection or the fits
    parse_args = importlib.import_module(module).parse_args
    out, message = _bad_out(tmp_path, case)
    with pytest.raises(SystemExit) as exc:
        parse_args(["--tiny", "--out", str(out)])
    assert exc.value.code == 2
    assert message.format(out) in capsys.readouterr().err


@pytest.mark.parametrize("module", PARSERS)
def test_a_new_or_existing_folder_or_a_link_to_one_is_taken(module, tmp_path):
    parse_args = importlib.import_module(module).parse_args
    (tmp_path / "folder").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "folder")
    for out in (tmp_path / "new" / "deeper", tmp_path / "folder", tmp_path / "link" / "new"):
        assert parse_args(["--tiny", "--out", str(out)]).out == out
