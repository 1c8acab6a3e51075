"""The run database read from Python, as a notebook reads a finished run."""

import pytest

from common.scenario import config
from orchestration import rundb
from orchestration.engine import run_in_memory


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), db_path=folder / "run.sqlite", sign=False).db.close()
    return folder


def test_a_run_folder_opens_as_its_run_database(run_folder):
    # as python -m orchestration.summary runs/<time> takes it; it was "unable to open database file"
    by_folder = rundb.open_existing(run_folder)
    assert by_folder.per_epoch("trace_P").shape == (3, 5)
    assert rundb.deterministic_contents(run_folder) == rundb.deterministic_contents(run_folder / "run.sqlite")
    with pytest.raises(FileNotFoundError):
        rundb.open_existing(run_folder / "nothing")


def test_readers_of_a_database_with_no_epoch_and_of_an_unknown_column(run_folder, tmp_path):
    # estimates() was "max() arg is an empty sequence" where per_epoch gives an empty array, and
    # centralized_column('bogus') sqlite3's "no such column" where per_epoch names the column
    rundb.RunDatabase(tmp_path / "empty.sqlite").close()
    empty = rundb.open_existing(tmp_path / "empty.sqlite")
    assert empty.estimates().shape == (0, 0, 0) and empty.per_epoch("trace_P").shape == (0, 0)
    db = rundb.open_existing(run_folder)
    assert db.estimates().shape == (3, 5, 4) and db.centralized_column("trace_P").shape == (3,)
    with pytest.raises(ValueError, match=r"^unknown centralized column 'bogus'$"):
        db.centralized_column("bogus")
