"""The board reads records and protocol definitions only (issue 18): building one imports no
algorithm and no torch, and a protocol's runs are told from what the store recorded of them
(leaderboard.protocol), not from run keys recomputed with the current defaults."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap

from leaderboard.protocol import select_protocol_runs
from suite.jobs import task_to_dict
from suite.registry import PROTOCOLS
from suite.runner import resolve
from suite.store import ResultsStore, RunKey
from suite.types import EpisodeRecord
from tests.leaderboard.stores import TINY_PROTOCOL, TINY_RUNS, write_protocol_runs, write_run


def test_building_a_board_imports_no_algorithm_and_no_torch(tmp_path):
    db, out = tmp_path / "r.db", tmp_path / "board"
    main = PROTOCOLS.get("main")
    with ResultsStore.open(db) as store:
        runs = {(label, 0): outcome for (label, seed), outcome in TINY_RUNS.items() if seed == 0}
        write_protocol_runs(store, main, runs)
    code = textwrap.dedent(f"""
        import sys
        from suite.cli import main
        assert main(["leaderboard", "--protocol", "main", "--db", {str(db)!r},
                     "--out", {str(out)!r}]) == 0
        print("loaded:", sorted(name for name in sys.modules
                                if name == "torch" or name.startswith(("torch.", "algos."))))
    """)
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    # ds-ahp-sac and sac seed 0
    assert f"**2 of {len(main.jobs())} runs finished; missing:" in result.stdout
    assert result.stdout.strip().splitlines()[-1] == "loaded: []"


def _write(store, key, task_spec, *, overrides=None, success=True):
    """A finished run of six 10-step episodes, with the overrides its record carries."""
    run_id = store.start_run(key, episodes_budget=6, config={}, task_spec=task_spec,
                             code_version="test", overrides=overrides)
    episodes = [EpisodeRecord(index, 1.0, 0.0, 10, 0, success, 0, 10 * (index + 1))
                for index in range(6)]
    store.finish_run(run_id, episodes, [{} for _ in episodes], wall_seconds=1.0, env_steps=60)


def _sac(seed):
    """sac's job of TINY_PROTOCOL for ``seed``, resolved with the current defaults."""
    job = next(job for job in TINY_PROTOCOL.jobs() if job.algorithm == "sac" and job.seed == seed)
    return resolve(job)


def test_runs_made_under_older_defaults_count_until_the_protocol_is_run_again(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        spec = task_to_dict(_sac(0).task)
        # sac seeds 0 and 1 made under older defaults (another config hash), recorded
        # before overrides were: the board takes them, as the store says what they were.
        for seed in (0, 1):
            _write(store, RunKey("nav2d", "sac", "default", "0ld0defaults", seed), spec)
        (_, sac, _) = select_protocol_runs(store, TINY_PROTOCOL).rows
        assert (sac.key.config_hash, sac.seeds) == ("0ld0defaults", [0, 1])
        # Seed 0 run again under the current defaults: the row is that configuration now,
        # and the seeds not yet run under it are missing (as `suite status` says).
        _write(store, _sac(0).key, spec, overrides={})
        selection = select_protocol_runs(store, TINY_PROTOCOL)
        (_, sac, _) = selection.rows
        assert (sac.key.config_hash, sac.seeds) == (_sac(0).key.config_hash, [0])
        assert "sac seeds 1,2" in selection.coverage()


def test_a_run_with_set_overrides_or_another_task_spec_is_not_the_protocols(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_protocol_runs(store, TINY_PROTOCOL, TINY_RUNS)
        # sac seed 2 with --set batch_size=128, made last: recorded, never counted.
        override = resolve(dataclasses.replace(_sac(2).job, overrides=(("batch_size", "128"),)))
        assert override.overrides == {"batch_size": 128}
        _write(store, override.key, task_to_dict(override.task), overrides=override.overrides)
        # and with the task's own 500 episodes: another task spec, another job.
        longer = resolve(dataclasses.replace(_sac(2).job, episodes=None))
        _write(store, longer.key, task_to_dict(longer.task), overrides={})
        selection = select_protocol_runs(store, TINY_PROTOCOL)
        (_, sac, _) = selection.rows
        assert sac.seeds == [0, 1] and sac.key.config_hash == _sac(0).key.config_hash
        assert selection.coverage() == "8 of 9 runs finished; missing: sac seed 2"
        assert store.find(override.key).overrides == {"batch_size": 128}


def test_an_override_that_changes_nothing_is_the_plain_run(tmp_path):
    plain = _sac(0)
    same = resolve(dataclasses.replace(
        plain.job, overrides=(("batch_size", str(plain.config.batch_size)),)))
    assert same.key == plain.key and same.overrides == {} and plain.overrides == {}
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_run(store, plain.key, task_to_dict(plain.task), [True] * 6, [0] * 6)
        assert store.find(plain.key).overrides is None  # not recorded: taken as none
        (_, sac, _) = select_protocol_runs(store, TINY_PROTOCOL).rows
        assert sac.seeds == [0]
