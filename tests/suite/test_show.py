"""`suite show`: every config key of every algorithm with its type, default and doc."""

import dataclasses

import pytest

from suite.cli import main
from suite.registry import ALGORITHMS
from suite.show import config_rows


@pytest.mark.parametrize("algorithm_id", ALGORITHMS.ids())
def test_every_config_key_has_a_type_a_default_and_a_one_line_doc(algorithm_id):
    config_class = ALGORITHMS.get(algorithm_id).load_config()
    rows = config_rows(config_class)
    assert [row[0] for row in rows] == [field.name for field in dataclasses.fields(config_class)]
    undocumented = [key for key, kind, default, doc in rows if not (kind and default and doc)]
    assert undocumented == []
    assert all("\n" not in doc for *_, doc in rows)


def test_show_sac_prints_its_keys_defaults_and_variants(capsys):
    assert main(["show", "sac-lag"]) == 0
    printed = capsys.readouterr().out
    assert "multiplier_lr         float            0.002" in printed
    assert "gamma" in printed and "discount" in printed
    assert "study-multiplier: multiplier_unit='step', multiplier_lr=0.01, multiplier_max=1.5" in printed


def test_show_a_task_and_an_unknown_name(capsys):
    assert main(["show", "nav2d"]) == 0
    printed = capsys.readouterr().out
    assert "cost limit: 0.3 per step" in printed and "max_episode_steps      300" in printed
    assert main(["show", "nav3d"]) == 2
    error = capsys.readouterr().err
    assert "'nav3d' is neither an algorithm" in error and "\n" == error[-1] and error.count("\n") == 1
