from dataclasses import dataclass

import pytest

from suite.config import build_config, config_hash
from suite.errors import ConfigError


@dataclass(frozen=True)
class ExampleConfig:
    lr: float = 3e-4
    batch_size: int = 256
    hidden: tuple[int, ...] = (64, 64)
    autotune: bool = True
    name: str = "x"


def test_unknown_key_is_refused_with_the_valid_keys():
    with pytest.raises(ConfigError, match="unknown config key.*lrr.*valid keys: autotune, batch_size"):
        build_config(ExampleConfig, {"lrr": 1})


def test_strings_from_the_command_line_are_converted():
    config = build_config(
        ExampleConfig, {"lr": "1e-3", "batch_size": "32", "hidden": "[8, 8]", "autotune": "false"}
    )
    assert config == ExampleConfig(lr=1e-3, batch_size=32, hidden=(8, 8), autotune=False)


def test_wrong_type_from_the_command_line_is_refused():
    with pytest.raises(ConfigError, match="batch_size expects int"):
        build_config(ExampleConfig, {"batch_size": "abc"})


def test_hash_is_stable_and_sensitive():
    assert config_hash(ExampleConfig()) == config_hash(ExampleConfig())
    assert config_hash(ExampleConfig()) != config_hash(ExampleConfig(lr=1e-3))
