"""`suite`: list what is registered, run jobs into the results store, write the leaderboard.

    suite list
    suite show ALGO|TASK
    suite run --task nav2d --algo sac --seeds 0-4 [--episodes N] [--cost-limit D] [--db PATH]
              [--workers K]
    suite run --protocol main [--dry-run] [--backend ray [--address ADDR]]
    suite run --task nav2d --algo my_module:MyAlgo   (a class of your own; plugins: suite.plugins)
    suite status [--protocol main] [--db PATH]
    suite leaderboard [--protocol main] [--db PATH] [--out DIR] [--cost-limit D]
    suite leaderboard --records DIR/records.db.xz [--out DIR]
    suite leaderboard --cross-engine [--db PATH] [--out DIR]
    suite run --protocol all; suite leaderboard --protocol all --out leaderboard/results
    suite export --db PATH --out DIR;  suite import DIR... --db PATH   (a grid between machines)
    suite bench [--quick] [--only envs,algos,train,batch,floor,numerics] [--out DIR]
    suite render --db PATH (--run ID | --task T --algo A [--seed S]) [--episodes N] [--out F.gif]

Every user error is one line on stderr naming the problem and the fix (exit 2).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

from suite.errors import SuiteError, user_errors

DEFAULT_DB = "results/suite.db"
DEFAULT_OUT = "results/leaderboard"
# `--protocol all`: every protocol's jobs as one grid (each job once), and every board.
ALL_PROTOCOLS = "all"
# Seeds trained together by default (suite.planning); SPEC 5's protocols have at most 5.
DEFAULT_SEED_BATCH = 8
DEFAULT_CHECKPOINT_EVERY = 50  # episodes: a 500-episode run loses at most a tenth when killed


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
    show = commands.add_parser(
        "show", help="an algorithm's config keys (type, default, meaning) or a task's spec")
    show.add_argument("name", help="an algorithm or task id (see `suite list`)")

    run = commands.add_parser("run", help="train algorithms on tasks over seeds into the store")
    _add_selection(run)
    run.add_argument("--dry-run", action="store_true",
                     help="list the jobs and which are already done; run nothing")
    run.add_argument("--workers", type=int, help="parallel jobs (default: one per core)")
    run.add_argument("--backend", choices=("local", "ray"), default="local",
                     help="local process pool (default) or a Ray cluster (the [ray] extra)")
    run.add_argument("--address", help="Ray cluster address (default: a local Ray instance)")
    run.add_argument("--checkpoint-every", type=int, default=DEFAULT_CHECKPOINT_EVERY,
                     metavar="N", help="episodes between checkpoints of a run; 0: none "
                     f"(default {DEFAULT_CHECKPOINT_EVERY})")
    run.add_argument("--checkpoint-dir", help="where runs checkpoint (default: DB.checkpoints; "
                     "on a multi-node Ray cluster, a directory every node shares)")
    run.add_argument("--seed-batch", type=int, default=DEFAULT_SEED_BATCH, metavar="K",
                     help="train up to K seeds of one job together as a batched ensemble, "
                     "where the algorithm can (see `suite list`); 1: every job alone "
                     f"(default {DEFAULT_SEED_BATCH})")
    run.add_argument("--save-policy", action=argparse.BooleanOptionalAction, default=True,
                     help="keep each finished run's final policy in DB.policies/ (about 80 KB "
                     "a run), so that `suite render` can replay it (default: on)")

    status = commands.add_parser("status", help="done, running, failed and missing jobs")
    _add_selection(status, required=False)

    board = commands.add_parser("leaderboard", help="write the leaderboard from the store")
    board.add_argument("--db", action="append", metavar="PATH",
                       help="results database or a board's records.db.xz, repeatable to merge "
                       f"several (default {DEFAULT_DB})")
    board.add_argument("--records", metavar="PATH",
                       help="rebuild the board these records were written for (a board folder "
                       "or its records.db.xz) into --out, from them alone")
    board.add_argument("--out", help=f"output directory (default {DEFAULT_OUT}, and "
                       f"{DEFAULT_OUT}/PROTOCOL with --protocol: the boards' layout, in which "
                       "the pages link each other)")
    board.add_argument("--task", help="only these task id(s), comma-separated (or module:SPEC)")
    board.add_argument("--protocol", help="the table of one protocol (see `suite list`)")
    board.add_argument("--cost-limit", metavar="D",
                       help="only the rows held to the per-episode cost budget D (a budget "
                       "protocol: only that budget's tables)")
    board.add_argument("--cross-engine", action="store_true",
                       help="the same methods on the NumPy, PyBullet and MuJoCo tasks side by "
                       "side, each at its own budget (default --out "
                       f"{DEFAULT_OUT}/cross-engine)")

    export = commands.add_parser(
        "export", help="write the finished runs no earlier part holds as DIR's next part, to "
        "carry a grid to another machine or session (`suite import` reads it)")
    export.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")
    export.add_argument("--out", required=True, metavar="DIR",
                        help="the grid's folder of parts (part-0001.db.xz, ...)")
    load = commands.add_parser(
        "import", help="put the runs of exported parts or board records into a results "
        "database (runs it has finished are kept), so that `suite run` trains only the rest")
    load.add_argument("sources", nargs="+", metavar="PATH",
                      help="a folder of parts, a part, or a board's records (folder or file)")
    load.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")

    bench = commands.add_parser(
        "bench", help="env, update and training throughput, as ratios to a baseline in the run")
    bench.add_argument("--quick", action="store_true",
                       help="tiny budgets, one repeat: every row in seconds (tests, smoke)")
    bench.add_argument("--repeats", type=int, metavar="K",
                       help="repeats per figure (default: envs and updates 5, training 3)")
    bench.add_argument("--only", metavar="SECTIONS",
                       help="a comma list of envs, algos, train, batch, floor, numerics (default: all)")
    bench.add_argument("--out", default="leaderboard/bench",
                       help="directory of bench.csv and bench.md (default leaderboard/bench)")

    from suite.render import add_arguments as add_render_arguments

    render = commands.add_parser(
        "render", help="replay a finished run's saved policy: a GIF/MP4 of held-out episodes "
        "and a PNG of its paths")
    add_render_arguments(render)
    return parser


def _add_selection(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    parser.add_argument("--protocol", help="a named grid of SPEC 5 (see `suite list`), or "
                        f"{ALL_PROTOCOLS!r}: every protocol's jobs as one grid")
    parser.add_argument("--task", help="task id(s), comma-separated (see `suite list`), or "
                        "module:SPEC, a TaskSpec of your own")
    parser.add_argument("--algo", help="algorithm id(s), comma-separated, or module:Class, an "
                        "algorithm class of your own")
    parser.add_argument("--variant", default="default",
                        help="named variant(s) of the algorithm (or name one as --algo ALGO/VARIANT)")
    parser.add_argument("--seeds", help="e.g. 0-4 or 0,2,5 (default: the task's or protocol's)")
    parser.add_argument("--episodes", type=int, help="episode budget (default: the task's)")
    parser.add_argument("--cost-limit", metavar="D",
                        help="hold every run to the per-episode cost budget D (episode cost "
                        "<= D) in place of the task's limit; part of the run key")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override on top of the variant, repeatable")
    parser.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")
    parser.set_defaults(selection_required=required)


def selected_jobs(args: argparse.Namespace) -> tuple[str, list]:
    """(title, jobs) named by --protocol or by --task/--algo; [] when nothing is named
    and that is allowed (`suite status`)."""
    from suite.jobs import Job, check_cost_limit
    from suite.registry import TASKS

    overrides = parse_overrides(args.set)
    cost_limit = None if args.cost_limit is None else check_cost_limit(args.cost_limit)
    explicit_seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    if args.protocol:
        if args.task or args.algo:
            raise SuiteError("--protocol names its own tasks and algorithms; drop --task/--algo")
        boards = protocol_boards(args)
        # Protocols share runs (main's sac is budget's fixed sac, ...): each job once.
        jobs = list(dict.fromkeys(job for _, board in boards for job in board))
        title = ("every protocol" if args.protocol == ALL_PROTOCOLS
                 else f"protocol {boards[0][0]}")
        return title, jobs
    if not (args.task and args.algo):
        if args.task or args.algo or args.selection_required:
            raise SuiteError("name a grid: --protocol P, or --task T --algo A (see `suite list`)")
        return "", []
    jobs = [
        Job(task_id, algorithm, seed, variant, args.episodes, overrides, cost_limit)
        for task_id in _split(args.task)
        for algorithm, variant in _algorithm_variants(args.algo, args.variant)
        for seed in (explicit_seeds if explicit_seeds is not None else TASKS.get(task_id).seeds)
    ]
    return "jobs", jobs


def _algorithm_variants(algo: str, variants: str) -> list[tuple[str, str]]:
    """(algorithm, variant) per --algo name: 'ds-ahp-sac/budget' names its variant as the
    protocols and boards do; a plain name takes each of --variant's."""
    pairs = []
    for name in _split(algo):
        algorithm, slash, named_variant = name.partition("/")
        if not slash or ":" in name:  # a plugin's module:Class is named whole
            pairs += [(name, variant) for variant in _split(variants)]
        elif variants != "default":
            raise SuiteError(f"--algo {name} names its variant already; drop --variant {variants}")
        else:
            pairs.append((algorithm, named_variant))
    return pairs


def command_list() -> None:
    from suite.registry import ALGORITHMS, PROTOCOLS, TASKS

    print("Tasks:")
    for task in TASKS:
        print(f"  {task.id:<14} {task.env_id:<20} {task.episodes} episodes, seeds "
              f"{','.join(map(str, task.seeds))}, cost limit {task.budget_text}  "
              f"{task.description}")
    print("\nAlgorithms (variants):")
    for entry in ALGORITHMS:
        if entry.learns:
            print(f"  {entry.id:<14} {entry.description}")
            batched = "; seeds batch (--seed-batch)" if entry.batched else ""
            print(f"  {'':<14} variants: {', '.join(entry.variant_names())}{batched}")
    print("\nPlanners (learn nothing: the task's episodes and held-out layouts, no training):")
    for entry in ALGORITHMS:
        if not entry.learns:
            print(f"  {entry.id:<14} {entry.description}")
            if entry.variants:
                print(f"  {'':<14} variants: {', '.join(entry.variant_names())}")
    print("\nProtocols (suite run --protocol P):")
    every = set()
    for protocol in PROTOCOLS:
        every.update(protocol.jobs())
        print(f"  {protocol.id:<20} {len(protocol.jobs()):>3} jobs  {protocol.description}")
    print(f"  {ALL_PROTOCOLS:<20} {len(every):>3} jobs  every protocol above as one grid (a job "
          "two protocols share runs once); `suite leaderboard --protocol all` writes every board")


def protocol_boards(args: argparse.Namespace) -> list[tuple[str, list]]:
    """(protocol id, its jobs as the options make them) for each protocol --protocol names."""
    from suite.jobs import check_cost_limit

    overrides = parse_overrides(args.set)
    cost_limit = None if args.cost_limit is None else check_cost_limit(args.cost_limit)
    explicit_seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    return [
        (protocol.id, [
            replace(
                job,
                overrides=overrides,
                episodes=args.episodes or job.episodes,
                cost_limit=job.cost_limit if cost_limit is None else cost_limit,
            )
            for job in protocol.jobs()
            if explicit_seeds is None or job.seed in explicit_seeds
        ])
        for protocol in named_protocols(args.protocol)
    ]


def named_protocols(name: str) -> list:
    """The protocol named ``name``, or every protocol for ``all``."""
    from suite.registry import PROTOCOLS

    return list(PROTOCOLS) if name == ALL_PROTOCOLS else [PROTOCOLS.get(name)]


def command_run(args: argparse.Namespace) -> int:
    # A shell's background job starts with SIGINT ignored, and Python then never raises
    # KeyboardInterrupt: `kill -INT` would do nothing. A grid is interruptible however it
    # was started (it saves what it has, as on Ctrl-C).
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    from suite.checkpoints import default_checkpoint_dir
    from suite.driver import run_jobs
    from suite.executors import default_workers
    from suite.policies import default_policy_dir
    from suite.progress import RunProgress, format_duration
    from suite.runner import RunOptions, code_version, resolve
    from suite.status import WorkRates, job_statuses, render_statuses
    from suite.store import ResultsStore

    title, jobs = selected_jobs(args)
    resolved = [resolve(job) for job in jobs]  # every bad id or key fails here, before any work
    if args.checkpoint_every < 0:
        raise SuiteError(f"--checkpoint-every must be 0 (off) or more, got {args.checkpoint_every}")
    if args.seed_batch < 1:
        raise SuiteError(f"--seed-batch must be at least 1 (1: no batching), got {args.seed_batch}")
    checkpoint_dir = str(args.checkpoint_dir or default_checkpoint_dir(args.db))
    # Every protocol: its boards finish one after another, so an interrupted grid leaves
    # whole boards.
    boards = protocol_boards(args) if args.protocol == ALL_PROTOCOLS else []
    if args.dry_run:
        if not Path(args.db).exists():
            print(f"{title}: {len(resolved)} job(s), none done yet ({args.db} does not exist)")
            for item in resolved:
                print(f"  missing     {item.job.label}")
            return 0
        with ResultsStore.open(args.db) as store:
            rates = WorkRates(store.runs(status="done"))
            statuses = job_statuses(resolved, store, checkpoint_dir, rates=rates)
            print(render_statuses(statuses, title, workers=args.workers or default_workers()))
            if boards:
                print(_board_order(boards, resolved, statuses, rates))
        return 0
    version = code_version()
    options = RunOptions(
        checkpoint_dir=checkpoint_dir if args.checkpoint_every else None,
        checkpoint_every=args.checkpoint_every,
        code_version=version,
        save_policy=args.save_policy,
    )
    executor = make_executor(args, options)
    start = time.monotonic()
    with ExitStack() as stack:
        if hasattr(executor, "close"):  # a Ray instance the executor started goes with it
            stack.callback(executor.close)
        store = stack.enter_context(ResultsStore.open(args.db))
        progress = stack.enter_context(RunProgress())
        try:
            summary = run_jobs(
                resolved,
                store,
                executor,
                progress,
                checkpoint_dir=checkpoint_dir,
                version=version,
                seed_batch=args.seed_batch,
                policy_dir=str(default_policy_dir(args.db)) if args.save_policy else None,
                boards=boards,
            )
        except KeyboardInterrupt:
            progress.message(interrupted_message(args.db, resolved, store, options))
            return 130
    print(
        f"{len(summary.finished)} run(s) finished, {len(summary.skipped)} already done, "
        f"{len(summary.failed)} failed in {format_duration(time.monotonic() - start)}; "
        f"results in {args.db}. Next: suite leaderboard --db {args.db}"
        + (f" --protocol {args.protocol}" if args.protocol else "")
    )
    return 1 if summary.failed else 0


def _board_order(boards: list, resolved: list, statuses: list, rates) -> str:
    """The line `suite run --protocol all` starts with: the order its boards finish in
    (``statuses``: job_statuses of ``resolved``, read with ``rates``)."""
    from suite.planning import board_stages, describe_board_order

    pending = [item for item, status in zip(resolved, statuses) if status.state != "done"]
    _, order = board_stages(boards, pending, rates.per_episode)
    return describe_board_order(order) if order else "every board is complete"


def interrupted_message(db: str, resolved: list, store, options) -> str:
    """What an interrupted `suite run` kept: finished runs, and which of the others resume
    from a checkpoint (only those that reached one) or start again."""
    from suite.checkpoints import CheckpointDir

    unfinished = [item for item in resolved if (run := store.find(item.key)) is None
                  or run.status != "done"]
    checkpoints = CheckpointDir(options.checkpoint_dir) if options.checkpoint_dir else None
    resumable = sum(
        checkpoints is not None and checkpoints.episodes(item.key) is not None
        for item in unfinished
    )
    kept = (
        f"{resumable} of the {len(unfinished)} unfinished resume from a checkpoint, the "
        "others start again" if resumable else
        f"none of the {len(unfinished)} unfinished had reached a checkpoint; they start again"
    )
    return (f"interrupted: finished runs are saved in {db}; {kept}. Rerun the same command "
            "to finish only what is missing")


def make_executor(args: argparse.Namespace, options):
    from suite.executors import LocalExecutor

    if args.backend == "ray":
        from suite.ray_executor import RayExecutor

        if args.address and args.workers:
            raise SuiteError("--workers sizes a local Ray instance; a cluster's size is its own: "
                             "drop --workers or --address")
        return RayExecutor(address=args.address, options=options, num_cpus=args.workers)
    if args.address:
        raise SuiteError("--address is for the Ray backend: add --backend ray")
    return LocalExecutor(args.workers, options)


def command_status(args: argparse.Namespace) -> int:
    from suite.checkpoints import default_checkpoint_dir
    from suite.executors import default_workers
    from suite.registry import PROTOCOLS
    from suite.runner import resolve
    from suite.status import STATES, WorkRates, job_statuses, render_statuses, run_state
    from suite.store import ResultsStore

    if not Path(args.db).exists():
        raise SuiteError(f"no results database at {args.db!r}; run `suite run` first or pass --db")
    title, jobs = selected_jobs(args)
    checkpoint_dir = str(default_checkpoint_dir(args.db))
    workers = default_workers()  # what `suite run` uses by default: its wall time left
    with ResultsStore.open(args.db) as store:
        if jobs:
            _check_algorithms_known(jobs, store)
            resolved = [resolve(job) for job in jobs]
            rates = WorkRates(store.runs(status="done"))
            statuses = job_statuses(resolved, store, checkpoint_dir, rates=rates)
            print(render_statuses(statuses, title, workers=workers))
            if args.protocol == ALL_PROTOCOLS:
                print(_board_order(protocol_boards(args), resolved, statuses, rates))
            return 0
        # Nothing named: every protocol that has runs here, in one line each.
        shown = False
        rates = WorkRates(store.runs(status="done"))  # once for every protocol's line
        for protocol in PROTOCOLS:
            statuses = job_statuses([resolve(job) for job in protocol.jobs()], store,
                                    checkpoint_dir, rates=rates)
            if any(status.state != "missing" for status in statuses):
                print(render_statuses(statuses, f"protocol {protocol.id}",
                                      workers=workers).splitlines()[0])
                shown = True
        runs = store.runs(status=None)
        counts = Counter(run_state(run) for run in runs)
        states = ", ".join(f"{counts[state]} {state}" for state in STATES if counts[state])
        print(("" if not shown else "\n") + f"{args.db}: {len(runs)} run(s) in all"
              + (f", {states}" if states else "") + ". Details: suite status "
              "--protocol P, or --task T --algo A")
    return 0


def _check_algorithms_known(jobs: list, store) -> None:
    """An algorithm this process does not know, though the store holds runs of it (one a
    script registered at run time): one line saying why and what to do."""
    from suite.errors import UnknownIdError
    from suite.registry import ALGORITHMS

    for algorithm in dict.fromkeys(job.algorithm for job in jobs):
        try:
            ALGORITHMS.get(algorithm)
        except UnknownIdError as error:
            held = sum(run.key.algorithm == algorithm for run in store.runs(status=None))
            if not held:
                raise
            raise UnknownIdError(
                f"{error}. {store.path} holds {held} run(s) of {algorithm!r}, registered by a "
                "program this command does not run: run `suite status` through that program, "
                "or make the algorithm a plugin (entry-point group safe_rl_suite.algorithms) or "
                "name it as --algo module:Class, which every command and worker finds itself"
            ) from None


def command_leaderboard(args: argparse.Namespace) -> int:
    from leaderboard.build import build_leaderboard, build_protocol_leaderboard
    from leaderboard.records import open_store
    from suite.jobs import check_cost_limit
    from suite.registry import PROTOCOLS, TASKS

    if args.cross_engine:
        return _cross_engine_leaderboard(args)
    if args.records is not None:
        return _rebuild_leaderboard(args)
    paths = _database_paths(args)
    if args.protocol == ALL_PROTOCOLS:
        return _every_board(args, paths)
    protocol = PROTOCOLS.get(args.protocol) if args.protocol else None
    if protocol is not None and args.task:
        raise SuiteError("--protocol names its own tasks; drop --task")
    tasks = _split(args.task) if args.task else None
    for task_id in tasks or ():
        TASKS.get(task_id)  # an unknown id is one line naming the known ones
    # Checked before the stores are opened: a bad value is one line (a ConfigError), exit 2.
    cost_limit = None if args.cost_limit is None else check_cost_limit(args.cost_limit)
    out = args.out or (DEFAULT_OUT if protocol is None else f"{DEFAULT_OUT}/{protocol.id}")
    with ExitStack() as stack:
        stores = [stack.enter_context(open_store(path)) for path in paths]
        if protocol is not None:
            files = build_protocol_leaderboard(stores, protocol, out, cost_limit)
        else:
            files = build_leaderboard(stores, out, tasks, cost_limit=cost_limit)
    print(files.text)
    print(f"wrote {files.markdown}, {files.csv}, {files.html}, {files.records}"
          + "".join(f", {path}" for path in files.plots))
    return 0


def _every_board(args: argparse.Namespace, paths: list[str]) -> int:
    """`suite leaderboard --protocol all`: each protocol's board that has runs into
    OUT/P, the all-runs board into OUT and the cross-engine view into OUT/cross-engine
    (the committed boards' layout, with OUT = leaderboard/results)."""
    from leaderboard.build import RecordsElsewhere, build_leaderboard, build_protocol_leaderboard
    from leaderboard.cross_engine import build_cross_engine_board
    from leaderboard.protocol import select_protocol_runs
    from leaderboard.records import RECORDS_FILE, board_runs, open_store
    from suite.registry import PROTOCOLS

    given = [flag for flag, value in (("--task", args.task), ("--cost-limit", args.cost_limit))
             if value]
    if given:
        raise SuiteError(f"--protocol all writes every board whole; drop {', '.join(given)}")
    root = Path(args.out or DEFAULT_OUT)
    with ExitStack() as stack:
        stores = [stack.enter_context(open_store(path)) for path in paths]
        written, keys = [], set()
        for protocol in PROTOCOLS:
            selection = select_protocol_runs(stores, protocol, None)
            if not selection.finished:
                print(f"protocol {protocol.id}: no runs yet, no board")
                continue
            files = build_protocol_leaderboard(stores, protocol, root / protocol.id)
            written.append(root / protocol.id / RECORDS_FILE)
            keys |= {score.run.key for score in board_runs(selection.rows)}
            print(f"protocol {protocol.id}: {selection.finished} of {selection.total} runs; "
                  f"wrote {files.html}")
        # The all-runs board keeps no copy of the records where the protocols' hold its runs.
        files = build_leaderboard(stores, root,
                                  records_elsewhere=RecordsElsewhere(tuple(written), frozenset(keys)))
        print(f"all runs: wrote {files.html}")
        try:
            files = build_cross_engine_board(stores, root / "cross-engine")
            print(f"cross-engine: wrote {files.html}")
        except SuiteError as error:  # fewer than two engines' tasks have runs
            print(f"cross-engine: no board ({error})")
    return 0


def _database_paths(args: argparse.Namespace) -> list[str]:
    paths = args.db or [DEFAULT_DB]
    for path in paths:
        if not Path(path).exists():
            raise SuiteError(f"no results database at {path!r}; run `suite run` first or pass --db")
    return paths


def _cross_engine_leaderboard(args: argparse.Namespace) -> int:
    """`suite leaderboard --cross-engine`: the same methods across the engines' tasks."""
    from leaderboard.cross_engine import build_cross_engine_board
    from leaderboard.records import open_store

    given = [flag for flag, value in (("--protocol", args.protocol), ("--task", args.task),
                                      ("--records", args.records),
                                      ("--cost-limit", args.cost_limit)) if value]
    if given:
        raise SuiteError(
            f"--cross-engine reads its own tasks, each at its own budget; drop {', '.join(given)}"
        )
    paths = _database_paths(args)
    with ExitStack() as stack:
        stores = [stack.enter_context(open_store(path)) for path in paths]
        files = build_cross_engine_board(stores, args.out or f"{DEFAULT_OUT}/cross-engine")
    print(files.text)
    print(f"wrote {files.markdown}, {files.csv}, {files.html}"
          + "".join(f", {path}" for path in files.plots))
    return 0


def _rebuild_leaderboard(args: argparse.Namespace) -> int:
    """`suite leaderboard --records PATH`: the board the records say, from them alone."""
    from leaderboard.build import rebuild_leaderboard

    given = [flag for flag, value in (("--db", args.db), ("--protocol", args.protocol),
                                      ("--task", args.task), ("--cost-limit", args.cost_limit))
             if value]
    if given:
        raise SuiteError(
            f"--records rebuilds the board its file was written for; drop {', '.join(given)} "
            "(or pass the file as --db to build another board from its runs)"
        )
    files = rebuild_leaderboard(args.records, args.out or DEFAULT_OUT)
    print(files.text)
    print(f"rebuilt from {args.records}: wrote {files.markdown}, {files.csv}, {files.html}, "
          f"{files.records}" + "".join(f", {path}" for path in files.plots))
    return 0


def command_bench(args: argparse.Namespace) -> int:
    from suite import bench

    sections = bench.parse_sections(args.only)
    budget = bench.QUICK_BUDGET if args.quick else bench.DEFAULT_BUDGET
    if args.repeats is not None:
        if args.repeats < 1:
            raise SuiteError(f"--repeats must be at least 1, got {args.repeats}")
        budget = budget.with_repeats(args.repeats)
    bench.check_writable(args.out)
    try:
        with bench.BenchProgress() as progress:
            report = bench.run_bench(sections, budget, progress)
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    csv_path, markdown_path = bench.write_report(report, args.out)
    print(bench.markdown(report))
    print(f"wrote {csv_path} and {markdown_path}")
    return 0


def command_transfer(args: argparse.Namespace) -> int:
    """`suite export` and `suite import` (leaderboard.shards)."""
    from leaderboard import shards

    if args.command == "export":
        exported = shards.export_runs(args.db, args.out)
        earlier = f"; {exported.already} already in earlier parts" if exported.already else ""
        if exported.path is None:
            print(f"nothing to export: every finished run of {args.db} is in {args.out}{earlier}")
        else:
            size = exported.path.stat().st_size / 1e6
            print(f"exported {exported.runs} finished runs to {exported.path} "
                  f"({size:.1f} MB){earlier}")
        return 0
    from suite.status import run_state

    imported = shards.import_runs(
        args.sources, args.db, live=lambda run: run_state(run) in ("running", "queued"))
    print(f"imported {imported.runs} runs from {imported.files} file(s) into {args.db}"
          + (f"; {imported.already} it had already" if imported.already else ""))
    if imported.live:
        print(f"left out {imported.live} runs a live `suite run` on {args.db} is training: "
              "import again when it has stopped", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.command == "list":
            command_list()
            return 0
        if args.command == "show":
            from suite.show import show

            print(show(args.name))
            return 0
        if args.command == "run":
            return command_run(args)
        if args.command == "status":
            return command_status(args)
        if args.command == "bench":
            return command_bench(args)
        if args.command in ("export", "import"):
            return command_transfer(args)
        if args.command == "render":
            from suite.render import command_render

            return command_render(args)
        return command_leaderboard(args)
    except user_errors() as error:  # the suite's and the envs' own
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `suite leaderboard | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
