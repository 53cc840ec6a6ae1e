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
        digest = hashlib.sha256(repr(dataclasses.astuple(key)).encode()).hexdigest()[:16]
        variant = "" if key.variant == "default" else f"_{key.variant}"
        return self.directory / f"{key.task}_{key.algorithm}{variant}_s{key.seed}_{digest}.pt"

    def save(
        self, key: RunKey, code_version: str, algorithm_state: dict[str, Any], state: TrainState
    ) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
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
        self.path(key).unlink(missing_ok=True)
        self.path(key).with_suffix(".json").unlink(missing_ok=True)


def default_checkpoint_dir(db_path: str | Path) -> Path:
    db_path = Path(db_path)
    return db_path.with_name(db_path.name + ".checkpoints")
