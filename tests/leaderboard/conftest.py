"""The tiny protocol's leaderboard, built once for the tests that read its files."""

import pytest

from leaderboard.build import build_protocol_leaderboard
from suite.store import ResultsStore
from tests.leaderboard.stores import (
    TINY_DIAGNOSTICS,
    TINY_PROTOCOL,
    TINY_RUNS,
    write_protocol_runs,
)


@pytest.fixture(scope="session")
def protocol_board(tmp_path_factory):
    folder = tmp_path_factory.mktemp("protocol_board")
    with ResultsStore.open(folder / "r.db") as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS, TINY_DIAGNOSTICS)
        return build_protocol_leaderboard(store, TINY_PROTOCOL, folder / "board")
