"""The envs stand alone (issue 18): they depend on NumPy, Gymnasium and their engine only,
never on the framework, so ``import envs`` and ``gymnasium.make`` load no ``suite`` and no
torch, and print nothing."""

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

import gymnasium
import pytest

import envs  # noqa: F401  (registers the ids)

ENVS_DIR = Path(__file__).resolve().parents[2] / "envs"
# What envs/ may import besides the standard library and itself: NumPy, Gymnasium (and
# its notices package, silenced before gymnasium loads) and the engines.
ALLOWED = {"numpy", "gymnasium", "farama_notifications", "pybullet", "safety_gymnasium", "mujoco"}
PURE_NUMPY_IDS = sorted(
    env_id
    for env_id, spec in gymnasium.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith("envs.nav2d:")
)
BULLET_IDS = sorted(
    env_id
    for env_id, spec in gymnasium.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith("envs.bullet_nav:")
)
# Run in a fresh interpreter: the ids named on the command line are made, reset and
# stepped; then every framework module and torch that got loaded is printed.
PROBE = """
import sys, envs, gymnasium
for env_id in sys.argv[1:]:
    env = gymnasium.make(env_id)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.close()
loaded = sorted(name for name in sys.modules
                if name in ("suite", "torch") or name.startswith(("suite.", "torch.")))
print("LOADED", loaded)
"""


def _probe(env_ids: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PROBE, *env_ids], capture_output=True,
                          text=True, check=True)


def test_the_pure_numpy_ids_are_the_two_nav2d_tasks():
    assert PURE_NUMPY_IDS == ["SafeNav2D-v0", "SafeNav2DHard-v0"]


def test_making_the_pure_numpy_envs_loads_neither_the_suite_nor_torch():
    result = _probe(PURE_NUMPY_IDS)
    assert result.stdout.splitlines()[-1] == "LOADED []"
    assert result.stderr == ""


@pytest.mark.skipif(importlib.util.find_spec("pybullet") is None, reason="pybullet not installed")
def test_making_the_pybullet_envs_loads_neither_the_suite_nor_torch():
    result = _probe(BULLET_IDS)
    assert result.stdout.splitlines()[-1] == "LOADED []"


def test_importing_envs_prints_nothing():
    result = subprocess.run([sys.executable, "-c", "import envs"], capture_output=True,
                            text=True, check=True)
    assert (result.stdout, result.stderr) == ("", "")


def test_no_env_module_imports_the_framework_or_anything_beyond_numpy_gymnasium_and_engines():
    stdlib = set(sys.stdlib_module_names)
    found = []
    for path in sorted(ENVS_DIR.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):  # function-level imports too
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in modules:
                top = module.split(".")[0]
                if top not in stdlib and top != "envs" and top not in ALLOWED:
                    found.append(f"{path.name}: {module}")
    assert found == []
