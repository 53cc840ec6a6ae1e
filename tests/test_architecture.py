"""The dependency rule between the packages (docs/architecture.md), read from the imports.

Every import counts, a function-local one too: a lazy import keeps start-up cheap, it
does not make a dependency go away.
"""

import ast
import itertools
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("envs", "tasks", "algos", "suite", "leaderboard")

# The framework's vocabulary, which every layer above the envs may use: the types of the
# interfaces, the errors, the registry, plugin loading, config building and what a job is.
CONTRACT = {"suite.types", "suite.errors", "suite.entries", "suite.registry", "suite.plugins",
            "suite.config", "suite.jobs"}
# What the leaderboard reads besides the contract: the store and the metric definitions.
LEADERBOARD_READS = CONTRACT | {"suite.store", "suite.metrics"}
# The command line sits on top of everything and may call the leaderboard.
ENTRY_POINTS = {"suite.cli"}
MAX_LINES = 700


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """module -> the project modules it imports (by their full dotted names)."""
    found: dict[str, set[str]] = defaultdict(set)
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            module = _module_name(path)
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                found[module].update(name for name in names if name.split(".")[0] in PACKAGES)
    return found


def _within(name: str, allowed: set[str]) -> bool:
    return any(name == prefix or name.startswith(prefix + ".") for prefix in allowed)


def _allowed(module: str) -> set[str]:
    """What ``module`` may import from the project (beyond its own package, see below)."""
    package = module.split(".")[0]
    if package == "envs":
        return {"envs"}
    if package == "tasks":
        return {"tasks", "envs"} | CONTRACT
    if module == "algos.common" or module.startswith("algos.common."):
        return {"algos.common", "envs"} | CONTRACT
    if package == "algos":
        return {"algos", "envs"} | CONTRACT
    if package == "leaderboard":
        return {"leaderboard", "tasks"} | LEADERBOARD_READS
    if module in CONTRACT:
        return CONTRACT
    if module in ENTRY_POINTS:
        return set(PACKAGES)
    return {"suite", "envs", "tasks", "algos"}  # the framework: everything but the board


def test_every_import_follows_the_dependency_rule():
    broken = sorted(
        f"{module} imports {name}"
        for module, names in _imports().items()
        for name in names
        if not _within(name, _allowed(module))
    )
    assert broken == []


def test_the_contract_does_not_reach_into_the_framework():
    # The rule above in its sharpest form, asserted on its own so that a failure says
    # which promise broke: the vocabulary every package uses pulls in nothing else.
    imports = _imports()
    assert {module: sorted(imports[module] - CONTRACT) for module in CONTRACT
            if imports[module] - CONTRACT} == {}


def test_no_import_cycle_between_modules():
    imports = _imports()
    modules = set(imports) | {name for names in imports.values() for name in names}

    def targets(module: str) -> set[str]:
        # `from suite.bench import x` depends on the package module suite.bench.
        return {name for name in imports.get(module, ()) if name in modules and name != module}

    cycles: list[list[str]] = []
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(module: str) -> None:
        state[module] = 1
        path.append(module)
        for target in sorted(targets(module)):
            if state.get(target) == 1:
                cycles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target)
        path.pop()
        state[module] = 2

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for module in sorted(modules):
        if module not in state:
            visit(module)
    # A package's __init__ re-exporting its modules, which import each other's siblings
    # by the package path, is not a cycle between two rooms: only cross-module ones count.
    real = [cycle for cycle in cycles
            if not all(_same_package_reexport(a, b) for a, b in itertools.pairwise(cycle))]
    found = [" -> ".join(cycle) for cycle in real]
    assert found == [], found


def _same_package_reexport(importer: str, imported: str) -> bool:
    return importer.startswith(imported + ".") or imported.startswith(importer + ".")


def test_the_rule_catches_what_it_forbids():
    # The checker itself: the layers it must refuse are refused.
    assert not _within("suite.runner", _allowed("leaderboard.protocol"))
    assert not _within("algos.sac", _allowed("leaderboard.aggregate"))
    assert not _within("suite.config", _allowed("envs.nav2d"))
    assert not _within("algos.sac", _allowed("algos.common.networks"))
    assert not _within("suite.batched", _allowed("algos.sac"))
    assert not _within("leaderboard.build", _allowed("suite.runner"))
    assert _within("leaderboard.build", _allowed("suite.cli"))
    assert _within("suite.types", _allowed("tasks.nav2d"))


def test_no_source_file_is_over_700_lines():
    long = {
        str(path.relative_to(ROOT)): count
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
        if (count := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert long == {}
