"""A finished run's final policy, kept beside the results database and rebuilt from it.

`suite run` keeps, for every run it finishes, what acting needs: the
``policy_state()`` of the policy its held-out evaluation ran (the algorithm
itself, or a seed batch's finished ``policy(member)``; the optional pair
:class:`suite.types.PolicyState`), a few tens of kilobytes. Nothing else: no
critic, optimiser, replay or random stream. Taking it draws no random number
and changes no float, so a run's stored numbers are the same with or without it
(tested).

Files: one per run key in ``DB.policies/`` (``<task>_<algorithm>[_<variant>]_s<seed>_<digest>.pt``,
the digest covering the whole key), a ``torch.save`` of plain values and tensors
that ``torch.load(..., weights_only=True)`` reads: ``format``, ``key``,
``code_version`` and ``policy``. Only the driver writes them, before it marks the
run done, through a temporary name and a rename.

:func:`load_run_policy` rebuilds the algorithm from the run's stored config and
task spec (checked against its run key), loads the saved state and returns an
unbatched :class:`suite.types.Algorithm` that acts as the run's final policy did:
on the run's held-out layouts it reproduces the run's stored evaluation.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from pathlib import Path
from typing import Any

from suite.config import build_config, config_hash, config_to_dict
from suite.errors import SuiteError
from suite.jobs import task_to_dict
from suite.registry import ALGORITHMS
from suite.store import RunKey, RunRow
from suite.types import Algorithm, PolicyState, TaskSpec

FORMAT = 1


def default_policy_dir(db_path: str | Path) -> Path:
    """``DB.policies``: where the runs of the database at ``db_path`` keep their policies."""
    db_path = Path(db_path)
    return db_path.with_name(db_path.name + ".policies")


def unsaved_reason(algorithm_id: str) -> str:
    """Why a run of ``algorithm_id`` kept no policy, in a few words (its class lacks the pair)."""
    entry = ALGORITHMS.get(algorithm_id)
    holder = (
        f"the final policy of {entry.load().__name__}'s members (policy(member))"
        if entry.batched
        else entry.load().__name__
    )
    return (
        f"{holder} has no policy_state() / load_policy_state() (the optional pair of "
        "suite.types.PolicyState), so the suite cannot tell what acting needs"
    )


class PolicyDir:
    """The saved policies of one results database (``DB.policies/`` by default)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def path(self, key: RunKey) -> Path:
        return self.directory / f"{key.file_stem()}.pt"

    def save(self, key: RunKey, code_version: str, state: dict[str, Any]) -> Path:
        import torch

        self.directory.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT,
            "key": dataclasses.asdict(key),
            "code_version": code_version,
            "policy": state,
        }
        path = self.path(key)
        temporary = path.with_suffix(f".tmp{os.getpid()}")
        torch.save(payload, temporary)
        os.replace(temporary, path)  # atomic: never a half-written policy
        return path

    def load(self, key: RunKey) -> dict[str, Any] | None:
        """The run's saved policy state, or None where none was saved."""
        import torch

        path = self.path(key)
        if not path.exists():
            return None
        try:
            payload = torch.load(path, weights_only=True)
        except Exception as error:  # noqa: BLE001  (a truncated or foreign file)
            raise SuiteError(f"{path} is not a saved policy ({error}); delete it") from None
        if payload.get("format") != FORMAT or payload.get("key") != dataclasses.asdict(key):
            raise SuiteError(
                f"{path} holds another run's policy or another format; delete it"
            )
        return payload["policy"]


def save_policy(directory: str | Path, key: RunKey, code_version: str,
                state: dict[str, Any]) -> Path:
    """Write a run's policy state (the driver calls this; workers only return it)."""
    return PolicyDir(directory).save(key, code_version, state)


def run_task(run: RunRow) -> TaskSpec:
    """The task spec a stored run ran under (JSON's lists back to tuples)."""
    values = {name: _tuples(value) for name, value in run.task_spec.items()}
    values["env_kwargs"] = dict(values.get("env_kwargs") or {})
    try:
        return TaskSpec(**values)
    except (TypeError, ValueError) as error:
        raise SuiteError(
            f"run {run.run_id}'s stored task spec does not fit this suite's TaskSpec ({error})"
        ) from None


def run_config(run: RunRow) -> Any:
    """The algorithm config a stored run ran with, rebuilt from its stored values."""
    entry = ALGORITHMS.get(run.key.algorithm)
    values = {name: _tuples(value) for name, value in run.config.items()}
    return build_config(entry.load_config(), values)


def load_run_policy(run: RunRow, state: dict[str, Any]) -> Algorithm:
    """The run's final policy: its algorithm rebuilt from the stored config and task spec,
    ``state`` (its saved policy state) loaded; acts with ``act(obs, deterministic=True)``."""
    from suite.runner import make_env
    from suite.seeding import run_seeds

    task, config = run_task(run), run_config(run)
    fingerprint = config_hash({"config": config_to_dict(config), "task": task_to_dict(task)})
    if fingerprint != run.key.config_hash:
        raise SuiteError(
            f"run {run.run_id}'s stored config and task rebuild to config hash {fingerprint}, "
            f"not its key's {run.key.config_hash}: this suite's {run.key.algorithm} config "
            "reads them differently, so its policy cannot be rebuilt faithfully"
        )
    entry = ALGORITHMS.get(run.key.algorithm)
    algorithm_class = entry.load()
    env = make_env(task)
    try:
        spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    finally:
        env.close()
    # The run's own algorithm stream: whatever the constructor draws is overwritten by the
    # loaded state, but the rebuilt object is then the run's, not some other seed's.
    rng = run_seeds(run.key.seed).algorithm
    if entry.batched:
        ensemble = algorithm_class(**spaces, task=task, config=config, rngs=[rng])
        ensemble.finish(0)  # member 0's policy, into which the saved state goes
        policy = ensemble.policy(0)
    else:
        policy = algorithm_class(**spaces, task=task, config=config, rng=rng)
    if not isinstance(policy, PolicyState):
        raise SuiteError(f"{unsaved_reason(run.key.algorithm)}; its policy cannot be loaded")
    policy.load_policy_state(copy.deepcopy(state))
    return policy


def _tuples(value: Any) -> Any:
    """JSON's lists as the tuples configs and task specs hold (dicts kept, values converted)."""
    if isinstance(value, list):
        return tuple(_tuples(item) for item in value)
    if isinstance(value, dict):
        return {name: _tuples(item) for name, item in value.items()}
    return value
