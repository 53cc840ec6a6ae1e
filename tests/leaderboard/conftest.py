"""The tiny protocol's leaderboard, built once for the tests that read its files."""

import pytest

from leaderboard.build import build_leaderboard, build_protocol_leaderboard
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


@pytest.fixture(scope="session")
def board_layout(tmp_path_factory):
    """A layout of two boards (leaderboard.boards): the tiny protocol's in ROOT/tiny, written
    first, then the all-runs board in ROOT. -> (all-runs files, protocol files)."""
    folder = tmp_path_factory.mktemp("board_layout")
    with ResultsStore.open(folder / "r.db") as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS, TINY_DIAGNOSTICS)
        protocol = build_protocol_leaderboard(store, TINY_PROTOCOL, folder / "boards" / "tiny")
        all_runs = build_leaderboard(store, folder / "boards")
    return all_runs, protocol
