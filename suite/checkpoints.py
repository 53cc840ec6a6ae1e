"""Mid-run checkpoints: a long job saves itself every N episodes and resumes from there.

A checkpoint is one file per run key in a directory beside the results
database: the algorithm's ``state_dict`` (models, optimisers, buffers, random
streams) and the :class:`suite.rollout.TrainState` (episodes so far, the env's
generator). Files are written to a temporary name and renamed, so a process
killed while saving leaves the previous checkpoint whole. The driver removes a
run's file once the run is committed to the store.

A checkpoint made by another code version is not resumed (the run restarts):
a run's records must come from one version of the suite.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from suite.rollout import TrainResult, TrainState
from suite.store import RunKey
from suite.types import EpisodeRecord

FORMAT = 1


@dataclasses.dataclass(frozen=True)
class Resume:
    algorithm_state: dict[str, Any]
    train_state: TrainState


class CheckpointDir:
    """The checkpoints of one results database (``<db>.checkpoints/`` by default)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def path(self, key: RunKey) -> Path:
        return self.directory / f"{key.file_stem()}.pt"

    def save(
        self, key: RunKey, code_version: str, algorithm_state: dict[str, Any], state: TrainState
    ) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._drop_batch_of(key)  # the run goes on alone: its batch's file is stale
        payload = {
            "format": FORMAT,
            "key": dataclasses.asdict(key),
            "code_version": code_version,
            "algorithm": algorithm_state,
            "episodes": [dataclasses.astuple(record) for record in state.result.episodes],
            "diagnostics": state.result.diagnostics,
            "total_steps": state.result.total_steps,
            "wall_seconds": state.result.wall_seconds,
            "env_rng": state.env_rng,
        }
        path = self.path(key)
        temporary = path.with_suffix(f".tmp{os.getpid()}")
        torch.save(payload, temporary)
        os.replace(temporary, path)  # atomic: a kill mid-save keeps the old file
        # A few bytes beside it for `suite status`, which should not load the models.
        summary = path.with_suffix(".json")
        temporary = summary.with_suffix(f".tmp{os.getpid()}")
        temporary.write_text(json.dumps({"episodes": len(state.result.episodes)}))
        os.replace(temporary, summary)
        return path

    def episodes(self, key: RunKey) -> int | None:
        """Episodes the run's checkpoint holds (None: no checkpoint)."""
        try:
            return int(json.loads(self.path(key).with_suffix(".json").read_text())["episodes"])
        except (OSError, ValueError, KeyError):
            return None

    def load(self, key: RunKey, code_version: str) -> Resume | None:
        """The run's checkpoint, or None when there is none usable (then it is removed)."""
        path = self.path(key)
        if not path.exists():
            return None
        try:
            payload = torch.load(path, weights_only=True)
        except Exception:  # noqa: BLE001  (a truncated or foreign file: start over)
            self.discard(key)
            return None
        if (
            payload.get("format") != FORMAT
            or payload.get("key") != dataclasses.asdict(key)
            or payload.get("code_version") != code_version
        ):
            self.discard(key)
            return None
        result = TrainResult(
            episodes=[EpisodeRecord(*values) for values in payload["episodes"]],
            diagnostics=list(payload["diagnostics"]),
            total_steps=int(payload["total_steps"]),
            wall_seconds=float(payload["wall_seconds"]),
        )
        return Resume(payload["algorithm"], TrainState(result, payload["env_rng"]))

    def discard(self, key: RunKey) -> None:
        """Remove the run's checkpoint, and the seed batch's it belongs to, if any."""
        self._drop_batch_of(key)
        self.path(key).unlink(missing_ok=True)
        self.path(key).with_suffix(".json").unlink(missing_ok=True)

    def batch_of(self, key: RunKey) -> str | None:
        """The file name of the seed batch whose checkpoint holds this run, if any."""
        try:
            batch = json.loads(self.path(key).with_suffix(".json").read_text()).get("batch")
        except (OSError, ValueError, AttributeError):
            return None
        return batch if batch and (self.directory / batch).exists() else None

    def _drop_batch_of(self, key: RunKey) -> None:
        batch = self.batch_of(key)
        if batch:
            (self.directory / batch).unlink(missing_ok=True)

    # -- seed batches (suite.batched): one file for the batch, a sidecar per member

    def batch_path(self, keys: list[RunKey]) -> Path:
        digest = hashlib.sha256(
            repr([dataclasses.astuple(key) for key in keys]).encode()
        ).hexdigest()[:16]
        first = keys[0]
        variant = "" if first.variant == "default" else f"_{first.variant}"
        seeds = "-".join(str(key.seed) for key in keys)
        return self.directory / f"{first.task}_{first.algorithm}{variant}_batch_s{seeds}_{digest}.pt"

    def save_batch(
        self, keys: list[RunKey], code_version: str, state: dict[str, Any], episodes: list[int]
    ) -> Path:
        """Save a seed batch's state; each member's sidecar names the batch file and
        the member's episodes, so `suite status` reads it as that run's checkpoint."""
        self.directory.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT,
            "keys": [dataclasses.asdict(key) for key in keys],
            "code_version": code_version,
            "state": state,
        }
        path = self.batch_path(keys)
        temporary = path.with_suffix(f".tmp{os.getpid()}")
        torch.save(payload, temporary)
        os.replace(temporary, path)
        for key, done in zip(keys, episodes):
            summary = self.path(key).with_suffix(".json")
            temporary = summary.with_suffix(f".tmp{os.getpid()}")
            temporary.write_text(json.dumps({"episodes": done, "batch": path.name}))
            os.replace(temporary, summary)
        return path

    def load_batch(self, keys: list[RunKey], code_version: str) -> dict[str, Any] | None:
        """The seed batch's saved state, or None when there is none usable (then removed)."""
        path = self.batch_path(keys)
        if not path.exists():
            return None
        try:
            payload = torch.load(path, weights_only=True)
        except Exception:  # noqa: BLE001  (a truncated or foreign file: start over)
            payload = None
        if (
            payload is None
            or payload.get("format") != FORMAT
            or payload.get("keys") != [dataclasses.asdict(key) for key in keys]
            or payload.get("code_version") != code_version
        ):
            for key in keys:
                self.discard(key)
            path.unlink(missing_ok=True)
            return None
        return payload["state"]


def default_checkpoint_dir(db_path: str | Path) -> Path:
    db_path = Path(db_path)
    return db_path.with_name(db_path.name + ".checkpoints")
