"""`suite`: list what is registered, run jobs into the results store, write the leaderboard.

    suite list
    suite run --task nav2d --algo sac --seeds 0-4 [--episodes N] [--db PATH] [--workers K]
    suite leaderboard [--db PATH] [--out DIR]

Every user error is one line on stderr naming the problem and the fix (exit 2).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path

from suite.errors import SuiteError

DEFAULT_DB = "results/suite.db"
DEFAULT_OUT = "results/leaderboard"


def parse_seeds(text: str) -> list[int]:
    """'3', '0-4' (inclusive) or '0,2,5' (and mixes like '0-2,7')."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part[1:]:
                low, high = (int(value) for value in part.split("-", 1))
                if high < low:
                    raise ValueError
                seeds.extend(range(low, high + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise SuiteError(
            f"malformed seed range {text!r}: use a number (3), an inclusive range (0-4) "
            "or a comma list (0,2,5)"
        ) from None
    if any(seed < 0 for seed in seeds):
        raise SuiteError(f"seeds must be non-negative, got {text!r}")
    return list(dict.fromkeys(seeds))


def parse_overrides(items: Sequence[str]) -> tuple[tuple[str, str], ...]:
    overrides = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SuiteError(f"malformed --set {item!r}: use --set key=value, e.g. --set lr=1e-3")
        overrides.append((key.strip(), value.strip()))
    return tuple(overrides)


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line with the fix, like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise SuiteError(f"{message} (see `{self.prog} --help`)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="suite", description="A safe-RL benchmark suite.")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    commands.add_parser("list", help="list tasks, algorithms and variants")

    run = commands.add_parser("run", help="train algorithms on tasks over seeds into the store")
    run.add_argument("--task", required=True, help="task id(s), comma-separated (see `suite list`)")
    run.add_argument("--algo", required=True, help="algorithm id(s), comma-separated")
    run.add_argument("--variant", default="default", help="named variant(s) of the algorithm")
    run.add_argument("--seeds", help="e.g. 0-4 or 0,2,5 (default: the task's seeds)")
    run.add_argument("--episodes", type=int, help="episode budget (default: the task's)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="config override on top of the variant, repeatable")
    run.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")
    run.add_argument("--workers", type=int, help="parallel jobs (default: one per core)")

    board = commands.add_parser("leaderboard", help="write the leaderboard from the store")
    board.add_argument("--db", action="append", metavar="PATH",
                       help=f"results database, repeatable to merge several (default {DEFAULT_DB})")
    board.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    board.add_argument("--task", help="only these task id(s), comma-separated")
    return parser


def command_list() -> None:
    from suite.registry import ALGORITHMS, TASKS

    print("Tasks:")
    for task in TASKS:
        print(f"  {task.id:<14} {task.env_id:<20} {task.episodes} episodes, seeds "
              f"{','.join(map(str, task.seeds))}  {task.description}")
    print("\nAlgorithms (variants):")
    for entry in ALGORITHMS:
        print(f"  {entry.id:<14} {entry.description}")
        print(f"  {'':<14} variants: {', '.join(entry.variant_names())}")


def command_run(args: argparse.Namespace) -> int:
    from suite.driver import run_jobs
    from suite.executors import LocalExecutor
    from suite.progress import RunProgress
    from suite.registry import TASKS
    from suite.runner import Job, resolve
    from suite.store import ResultsStore

    overrides = parse_overrides(args.set)
    explicit_seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    jobs = [
        Job(task_id, algorithm, seed, variant, args.episodes, overrides)
        for task_id in _split(args.task)
        for algorithm in _split(args.algo)
        for variant in _split(args.variant)
        for seed in (explicit_seeds if explicit_seeds is not None else TASKS.get(task_id).seeds)
    ]
    resolved = [resolve(job) for job in jobs]  # every bad id or key fails here, before any work
    executor = LocalExecutor(args.workers)
    with ResultsStore.open(args.db) as store, RunProgress() as progress:
        try:
            summary = run_jobs(resolved, store, executor, progress)
        except KeyboardInterrupt:
            progress.message(
                f"interrupted: finished runs are saved in {args.db}; "
                "rerun the same command to restart the unfinished ones"
            )
            return 130
    print(
        f"{len(summary.finished)} run(s) finished, {len(summary.skipped)} already done, "
        f"{len(summary.failed)} failed; results in {args.db}. "
        f"Next: suite leaderboard --db {args.db}"
    )
    return 1 if summary.failed else 0


def command_leaderboard(args: argparse.Namespace) -> int:
    from leaderboard.build import build_leaderboard
    from suite.store import ResultsStore

    paths = args.db or [DEFAULT_DB]
    for path in paths:
        if not Path(path).exists():
            raise SuiteError(f"no results database at {path!r}; run `suite run` first or pass --db")
    with ExitStack() as stack:
        stores = [stack.enter_context(ResultsStore.open(path)) for path in paths]
        files = build_leaderboard(stores, args.out, _split(args.task) if args.task else None)
    print(files.text)
    print(f"wrote {files.markdown}, {files.csv}" + "".join(f", {path}" for path in files.plots))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.command == "list":
            command_list()
            return 0
        if args.command == "run":
            return command_run(args)
        return command_leaderboard(args)
    except SuiteError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `suite leaderboard | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
