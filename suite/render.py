"""`suite render`: a stored run's final policy replayed, as an animation and a picture of its paths.

    suite render --db DB (--run ID | --task T --algo A [--variant V] [--seed S])
                 [--episodes N] [--out PATH.gif|PATH.mp4] [--paths PATH.png]

It reads one finished run from the store, rebuilds its algorithm from the
stored config and task spec and loads the policy `suite run` kept for it
(:mod:`suite.policies`), then:

- **the animation** (``--out``, GIF, or MP4 where imageio has an ffmpeg
  backend): the deterministic policy on the run's first N held-out layouts,
  driven by :func:`suite.rollout.evaluate` itself, so these are the run's
  stored held-out episodes, step for step (the command says whether they
  match); every ``--frame-skip``-th step of the env's own ``rgb_array`` view
  (for SafeNav2D: the trail, the safety margin, collisions; ``--lidar`` adds
  the rays), a caption with the episode, step, cost so far and collisions,
  and each episode's last frame held for a second;
- **the paths** (``--paths``, PNG; SafeNav2D family only): the first held-out
  layout with N episodes on it, started from the start poses of the N
  held-out layouts (a start that would overlap this layout's obstacles is
  left out), each path coloured, its end marked (goal reached, or not), its
  collisions crossed, the margin drawn.

GIFs stay small: 256-pixel frames of a dozen flat colours, every second step,
encoded by Pillow through imageio, which stores only what changed between
frames (3 episodes: a few hundred kilobytes).

Every user error is one line (a :class:`~suite.errors.SuiteError`): no such
database or run, a run that is not done, a run with no saved policy, an env
that cannot render, imageio (or its ffmpeg backend) missing.
"""

from __future__ import annotations

import argparse
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from suite.errors import SuiteError

DEFAULT_EPISODES = 3
DEFAULT_FRAME_SKIP = 2
DEFAULT_FPS = 20  # frames per second of the animation: with a skip of 2, 4x real time (dt 0.1 s)
HOLD_SECONDS = 1.0  # each episode's last frame
CAPTION_HEIGHT = 32  # pixels above the view (a multiple of 16 keeps MP4 encoders happy)
INSTALL_RENDER = "pip install -c constraints.txt -e '.[render]'"
INSTALL_FFMPEG = "pip install imageio-ffmpeg"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`suite render`'s options (the CLI's parser calls this)."""
    parser.add_argument("--db", default="results/suite.db", help="results database "
                        "(default results/suite.db)")
    parser.add_argument("--run", type=int, metavar="ID", help="the run's id (run_id in the "
                        "store); or select it with --task/--algo/--variant/--seed")
    parser.add_argument("--task", help="the run's task id")
    parser.add_argument("--algo", help="the run's algorithm id")
    parser.add_argument("--variant", help="the run's variant (default: any)")
    parser.add_argument("--seed", type=int, help="the run's seed (default: any)")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, metavar="N",
                        help=f"held-out episodes to show (default {DEFAULT_EPISODES})")
    parser.add_argument("--out", metavar="PATH", help="the animation, .gif or .mp4 (default "
                        "DB.renders/<task>_<algo>_s<seed>_run<ID>.gif)")
    parser.add_argument("--paths", metavar="PATH", help="the picture of the paths, .png "
                        "(default: beside --out, <name>_paths.png)")
    parser.add_argument("--frame-skip", type=int, default=DEFAULT_FRAME_SKIP, metavar="K",
                        help=f"show every K-th step (default {DEFAULT_FRAME_SKIP})")
    parser.add_argument("--fps", type=int, default=DEFAULT_FPS,
                        help=f"animation frames per second (default {DEFAULT_FPS})")
    parser.add_argument("--lidar", action="store_true", help="draw the lidar rays (SafeNav2D)")


def command_render(args: argparse.Namespace) -> int:
    from suite.store import ResultsStore

    if not Path(args.db).exists():
        raise SuiteError(f"no results database at {args.db!r}; run `suite run` first or pass --db")
    for name in ("episodes", "frame_skip", "fps"):
        if getattr(args, name) < 1:
            raise SuiteError(f"--{name.replace('_', '-')} must be at least 1, "
                             f"got {getattr(args, name)}")
    with ResultsStore.open(args.db) as store:
        run = select_run(store, args)
        out = Path(args.out) if args.out else default_output(args.db, run)
        paths = Path(args.paths) if args.paths else out.with_name(f"{out.stem}_paths.png")
        check_outputs(out, paths)
        stored_evals = store.evals(run.run_id)
    result = render_run(
        args.db, run, episodes=args.episodes, out=out, paths_out=paths,
        frame_skip=args.frame_skip, fps=args.fps, lidar=args.lidar,
    )
    label = run_label(run)
    for index, record in enumerate(result.episodes):
        ending = f"reached the goal in {record.length} steps" if record.success else (
            f"did not reach the goal in {record.length} steps")
        print(f"episode {index + 1}: {ending}, return {record.episode_return:.1f}, cost "
              f"{record.episode_cost:.1f}, {record.collisions} collision(s)")
    compared = stored_evals[: len(result.episodes)]
    if compared:
        same = all(_same_episode(a, b) for a, b in zip(result.episodes, compared))
        print("these are the run's stored held-out episodes, step for step" if same else
              "note: these episodes differ from the run's stored held-out evaluation (another "
              "code version, or other CPU kernels, than the run's)")
    print(f"wrote {out} ({result.frames} frames, {out.stat().st_size / 1024:.0f} KB) for {label}")
    if result.paths_written:
        print(f"wrote {paths} ({paths.stat().st_size / 1024:.0f} KB): {result.paths_note}")
    else:
        print(f"no paths picture: {result.paths_note}")
    return 0


# ---------------------------------------------------------------------------
# Which run
# ---------------------------------------------------------------------------


def select_run(store: Any, args: argparse.Namespace) -> Any:
    """The one run ``--run`` or ``--task/--algo/--variant/--seed`` names, done; else one line."""
    runs = store.runs(status=None)
    if args.run is not None:
        if any(value is not None for value in (args.task, args.algo, args.variant, args.seed)):
            raise SuiteError("--run names one run; drop --task/--algo/--variant/--seed")
        found = [run for run in runs if run.run_id == args.run]
        if not found:
            raise SuiteError(f"no run {args.run} in {store.path} ({len(runs)} run(s) there; "
                             "`suite status --db DB` lists them)")
        run = found[0]
    else:
        if not (args.task and args.algo):
            raise SuiteError("name a run: --run ID, or --task T --algo A [--variant V] [--seed S]")
        matching = [
            run for run in runs
            if run.key.task == args.task and run.key.algorithm == args.algo
            and (args.variant is None or run.key.variant == args.variant)
            and (args.seed is None or run.key.seed == args.seed)
        ]
        done = [run for run in matching if run.status == "done"]
        if not done:
            wanted = " ".join(
                f"{flag} {value}" for flag, value in (
                    ("--task", args.task), ("--algo", args.algo), ("--variant", args.variant),
                    ("--seed", args.seed)) if value is not None)
            unfinished = f" ({len(matching)} not finished)" if matching else ""
            raise SuiteError(f"no finished run of {wanted} in {store.path}{unfinished}; "
                             "`suite status --db DB` lists the runs there")
        if len(done) > 1:
            listed = "; ".join(f"{run.run_id}: {run_label(run)}" for run in done[:8])
            raise SuiteError(f"{len(done)} finished runs match ({listed}"
                             f"{'; ...' if len(done) > 8 else ''}): pick one with --run ID "
                             "(or narrow with --variant/--seed)")
        run = done[0]
    if run.status != "done":
        raise SuiteError(f"run {run.run_id} ({run_label(run)}) is {run.status}: only a finished "
                         "run has a final policy")
    return run


def run_label(run: Any) -> str:
    variant = "" if run.key.variant == "default" else f"/{run.key.variant}"
    return (f"{run.key.task} {run.key.algorithm}{variant} seed {run.key.seed}, "
            f"{run.episodes_budget} episodes")


def default_output(db: str, run: Any) -> Path:
    variant = "" if run.key.variant == "default" else f"_{run.key.variant}"
    algorithm = run.key.algorithm.replace(":", "-")
    name = f"{run.key.task}_{algorithm}{variant}_s{run.key.seed}_run{run.run_id}.gif"
    return Path(f"{db}.renders") / name


def check_outputs(out: Path, paths: Path) -> None:
    """The output formats, and the encoders they need, before any work: one line each."""
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise SuiteError(f"--out {out}: the animation is written as .gif or .mp4; end the path "
                         "in one of them")
    if paths.suffix.lower() != ".png":
        raise SuiteError(f"--paths {paths}: the picture of the paths is a .png; end the path so")
    if not installed("imageio"):
        raise SuiteError(f"suite render writes its files with imageio, which is not installed: "
                         f"{INSTALL_RENDER}")
    if out.suffix.lower() == ".mp4" and not ffmpeg_backend():
        raise SuiteError(f"writing {out.name} needs an ffmpeg backend for imageio, and none is "
                         f"installed: {INSTALL_FFMPEG} (or write a .gif)")


def installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def ffmpeg_backend() -> str | None:
    """The imageio plugin that writes MP4 here (PyAV's, or imageio-ffmpeg's), or None."""
    if installed("av"):
        return "pyav"
    if installed("imageio_ffmpeg"):
        return "FFMPEG"
    return None


# ---------------------------------------------------------------------------
# Replaying the policy
# ---------------------------------------------------------------------------


@dataclass
class RenderResult:
    episodes: list = field(default_factory=list)  # EpisodeRecord of each animated episode
    frames: int = 0
    paths_written: bool = False
    paths_note: str = ""


def render_run(
    db: str | Path,
    run: Any,
    *,
    episodes: int,
    out: Path,
    paths_out: Path,
    frame_skip: int = DEFAULT_FRAME_SKIP,
    fps: int = DEFAULT_FPS,
    lidar: bool = False,
) -> RenderResult:
    """Load ``run``'s saved policy, animate ``episodes`` held-out episodes into ``out`` and
    draw the paths into ``paths_out`` (where the env is of the SafeNav2D family)."""
    import torch

    from suite.policies import PolicyDir, default_policy_dir, load_run_policy, run_task
    from suite.registry import ALGORITHMS
    from suite.rollout import evaluate
    from suite.seeding import run_seeds

    check_outputs(out, paths_out)
    entry = ALGORITHMS.get(run.key.algorithm)
    policies = PolicyDir(default_policy_dir(db))
    state = policies.load(run.key)
    if state is None:
        if entry.learns:
            raise SuiteError(
                f"run {run.run_id} ({run_label(run)}) has no saved policy in {policies.directory}"
                ": it was trained with --no-save-policy or before runs kept their policies, "
                "and a finished run is never run again; train it anew into another database "
                f"(suite run --task {run.key.task} --algo {run.key.algorithm} --seeds "
                f"{run.key.seed} --episodes {run.episodes_budget} --db NEW.db, with the run's "
                "other options) and render from there"
            )
        state = {}  # a non-learner is its config and task: nothing was trained
    task = run_task(run)
    torch.set_num_threads(1)  # as training evaluated it: the same numbers
    policy = load_run_policy(run, state)
    seeds = run_seeds(run.key.seed)
    env = make_render_env(task, lidar=lidar)
    recorder = FrameRecorder(env, frame_skip=frame_skip, max_steps=task.max_episode_steps,
                             caption=run_label(run).rsplit(",", 1)[0], episodes=episodes)
    try:
        records = evaluate(recorder, policy, episodes=episodes, seed=seeds.evaluation,
                           max_episode_steps=task.max_episode_steps)
        recorder.finish()
    finally:
        recorder.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    write_animation(out, recorder.frames, recorder.holds, fps)
    result = RenderResult(records, len(recorder.frames))
    result.paths_written, result.paths_note = draw_paths(
        task, policy, recorder.layouts, recorder.poses, seeds.evaluation, paths_out,
        title=f"{run_label(run).rsplit(',', 1)[0]}: held-out layout 1",
    )
    return result


def make_render_env(task: Any, *, lidar: bool) -> Any:
    """The task's env with ``render_mode="rgb_array"``, or one line saying why it cannot be."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    import envs  # noqa: F401  (registers the suite's env ids)

    spec = gym.spec(task.env_id)
    creator = spec.entry_point if callable(spec.entry_point) else load_env_creator(
        spec.entry_point)
    modes = list(getattr(creator, "metadata", {}).get("render_modes", []))
    if "rgb_array" not in modes:
        raise SuiteError(f"task {task.id}'s env {task.env_id} cannot render frames (its render "
                         f"modes: {', '.join(modes) or 'none'}); suite render needs 'rgb_array'")
    kwargs = dict(task.env_kwargs)
    if lidar:
        kwargs["render_lidar"] = True
    try:
        return gym.make(task.env_id, render_mode="rgb_array", **kwargs)
    except TypeError as error:
        reason = "; drop --lidar (only SafeNav2D draws the rays)" if lidar else ""
        raise SuiteError(f"task {task.id}'s env {task.env_id} cannot be built for rendering "
                         f"({str(error).splitlines()[0]}){reason}") from None


class FrameRecorder:
    """A pass-through env wrapper that keeps the frames of the animation: each episode's
    first frame, every ``frame_skip``-th step's and its last, with a caption; and each
    episode's layout and start pose (from the reset info and the env) for the paths."""

    def __init__(self, env: Any, *, frame_skip: int, max_steps: int | None, caption: str,
                 episodes: int) -> None:
        self.env = env
        self.frame_skip = frame_skip
        self.max_steps = max_steps
        self.caption = caption
        self.episodes = episodes
        self.frames: list[np.ndarray] = []
        self.holds: list[bool] = []  # True: an episode's last frame, shown longer
        self.layouts: list[Any] = []
        self.poses: list[tuple[float, float, float]] = []
        self._episode = 0
        self._tally = _Tally()
        self._pending: np.ndarray | None = None  # the latest frame not yet kept

    def __getattr__(self, name: str) -> Any:  # spaces, spec, unwrapped...: the env's
        return getattr(self.env, name)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        self.finish()
        obs, info = self.env.reset(**kwargs)
        self._episode += 1
        self._tally = _Tally()
        self.layouts.append(info.get("layout"))
        pose = getattr(self.env.unwrapped, "pose", None)
        self.poses.append(tuple(pose) if pose is not None else None)
        self._capture(keep=True)
        return obs, info

    def step(self, action: Any) -> tuple:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._tally.add(float(info.get("cost", 0.0)), bool(info.get("collision", False)),
                        bool(info.get("goal_reached", False)))
        ended = terminated or truncated or (
            self.max_steps is not None and self._tally.steps >= self.max_steps)
        self._tally.ended = bool(ended)
        self._capture(keep=ended or self._tally.steps % self.frame_skip == 0, hold=ended)
        return obs, reward, terminated, truncated, info

    def finish(self) -> None:
        """Keep the last frame of the episode in progress if it was skipped."""
        if self._pending is not None:
            self.frames.append(self._pending)
            self.holds.append(True)
            self._pending = None

    def close(self) -> None:
        self.env.close()

    def _capture(self, *, keep: bool, hold: bool = False) -> None:
        try:
            frame = self.env.render()
        except Exception as error:  # noqa: BLE001  (an engine's renderer: one line)
            raise SuiteError(f"the env could not render a frame ({type(error).__name__}: "
                             f"{error})") from None
        frame = caption_frame(np.asarray(frame, dtype=np.uint8), self._caption_lines())
        if keep:
            self.frames.append(frame)
            self.holds.append(hold)
            self._pending = None
        else:
            self._pending = frame

    def _caption_lines(self) -> tuple[str, str]:
        tally = self._tally
        status = ""
        if tally.ended:
            status = "  goal reached" if tally.goal else "  goal not reached"
        return (
            f"{self.caption}, held-out episode {self._episode}/{self.episodes}",
            f"step {tally.steps}  cost {tally.cost:.1f}  collisions {tally.collisions}{status}",
        )


@dataclass
class _Tally:
    steps: int = 0
    cost: float = 0.0
    collisions: int = 0
    goal: bool = False
    ended: bool = False

    def add(self, cost: float, collision: bool, goal: bool) -> None:
        self.steps += 1
        self.cost += cost
        self.collisions += collision
        self.goal = self.goal or goal


def caption_frame(frame: np.ndarray, lines: tuple[str, str]) -> np.ndarray:
    """``frame`` under a white strip of CAPTION_HEIGHT pixels holding two lines of text."""
    from PIL import Image, ImageDraw

    height, width = frame.shape[:2]
    canvas = Image.new("RGB", (width, height + CAPTION_HEIGHT), (255, 255, 255))
    canvas.paste(Image.fromarray(frame[..., :3]), (0, CAPTION_HEIGHT))
    draw = ImageDraw.Draw(canvas)
    font = _font(max(9, CAPTION_HEIGHT // 3))
    draw.text((4, 2), lines[0], fill=(30, 30, 30), font=font)
    draw.text((4, CAPTION_HEIGHT // 2), lines[1], fill=(30, 30, 30), font=font)
    draw.line([(0, CAPTION_HEIGHT - 1), (width, CAPTION_HEIGHT - 1)], fill=(200, 200, 200))
    return np.asarray(canvas)


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # a Pillow before 10.1: the fixed bitmap font
        return ImageFont.load_default()


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------


def write_animation(path: Path, frames: list[np.ndarray], holds: list[bool], fps: int) -> None:
    """GIF (Pillow, through imageio; only what changes between frames is stored) or MP4
    (imageio's ffmpeg backend); each episode's last frame shown for HOLD_SECONDS."""
    import imageio.v3 as iio

    if not frames:
        raise SuiteError("no frames to write")
    frame_ms = 1000.0 / fps
    if path.suffix.lower() == ".gif":
        durations = [max(frame_ms, 1000.0 * HOLD_SECONDS) if hold else frame_ms
                     for hold in holds]
        iio.imwrite(path, np.stack(frames), extension=".gif", plugin="pillow",
                    duration=durations, loop=0)
        return
    repeats = [max(1, round(HOLD_SECONDS * fps)) if hold else 1 for hold in holds]
    video = np.stack([frame for frame, count in zip(frames, repeats) for _ in range(count)])
    backend = ffmpeg_backend()
    if backend == "pyav":
        iio.imwrite(path, video, plugin="pyav", codec="libx264", fps=fps)
    else:
        iio.imwrite(path, video, plugin="FFMPEG", fps=fps, codec="libx264",
                    macro_block_size=16)


# Path colours of the picture (matplotlib's tab10, which reads on the view's pale fills).
PATH_COLOURS = ("#1f77b4", "#9467bd", "#2ca02c", "#8c564b", "#e377c2", "#17becf",
                "#bcbd22", "#7f7f7f", "#ff7f0e", "#d62728")


def draw_paths(task: Any, policy: Any, layouts: list, poses: list, seed: int, path: Path, *,
               title: str) -> tuple[bool, str]:
    """The picture of N episodes on the first held-out layout, from the N start poses;
    (written, what it shows or why it was not written)."""
    from envs.layout import Layout
    from envs.nav2d_render import TopView
    from suite.rollout import evaluate

    first = layouts[0] if layouts else None
    if not isinstance(first, Layout) or any(pose is None for pose in poses):
        return False, (f"task {task.id}'s env gives no layout and pose (the SafeNav2D family "
                       "does); the animation is all there is")
    env = make_render_env(task, lidar=False)
    try:
        params = env.unwrapped.params
        starts = [pose for pose in poses if _free_start(env, first, pose)]
        tracer = PathTracer(env, first, starts)
        records = evaluate(tracer, policy, episodes=len(starts), seed=seed,
                           max_episode_steps=task.max_episode_steps)
    finally:
        env.close()
    left_out = len(poses) - len(starts)
    view = TopView(first, params, size=720)
    _plot_paths(path, view, tracer.paths, tracer.collisions, records, title)
    starts_named = ("the start pose of held-out layout 1" if len(poses) == 1 else
                    f"the start poses of held-out layouts 1-{len(poses)}")
    note = f"{len(starts)} episode(s) on held-out layout 1, from {starts_named}"
    if left_out:
        note += f" ({left_out} start(s) left out: they overlap this layout's obstacles)"
    return True, note


def _free_start(env: Any, layout: Any, pose: tuple[float, float, float]) -> bool:
    """Whether ``pose`` is a valid start on ``layout`` (the env refuses an overlapping one)."""
    from envs.errors import EnvConfigError

    try:
        env.reset(options={"layout": layout, "pose": pose})
    except EnvConfigError:
        return False
    return True


class PathTracer:
    """A pass-through env wrapper whose resets put the vehicle on ``layout`` at each of
    ``starts`` in turn, and which keeps each episode's centre path and collision points."""

    def __init__(self, env: Any, layout: Any, starts: list) -> None:
        self.env = env
        self.layout = layout
        self.starts = list(starts)
        self.paths: list[list[tuple[float, float]]] = []
        self.collisions: list[list[tuple[float, float]]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        start = self.starts[len(self.paths)]
        obs, info = self.env.reset(seed=kwargs.get("seed"),
                                   options={"layout": self.layout, "pose": start})
        self.paths.append([self._position()])
        self.collisions.append([])
        return obs, info

    def step(self, action: Any) -> tuple:
        result = self.env.step(action)
        self.paths[-1].append(self._position())
        if result[4].get("collision", False):
            self.collisions[-1].append(self._position())
        return result

    def _position(self) -> tuple[float, float]:
        x, y, _ = self.env.unwrapped.pose
        return float(x), float(y)


def _plot_paths(path: Path, view: Any, paths: list, collisions: list, records: list,
                title: str) -> None:
    """The view's background (margins, obstacles, goal) under the paths, with a legend."""
    from matplotlib.figure import Figure

    size = view.layout.world_size
    figure = Figure(figsize=(6.0, 6.0), dpi=110)
    axes = figure.add_subplot()
    axes.imshow(view.background, extent=(0.0, size, 0.0, size), interpolation="bilinear")
    for index, (points, hits, record) in enumerate(zip(paths, collisions, records)):
        colour = PATH_COLOURS[index % len(PATH_COLOURS)]
        xy = np.asarray(points)
        ending = "goal" if record.success else "no goal"
        label = (f"start {index + 1}: {ending}, {record.length} steps, cost "
                 f"{record.episode_cost:.1f}, {record.collisions} collision(s)")
        axes.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.8, label=label)
        axes.plot(*xy[0], marker="o", color=colour, markersize=6)
        axes.plot(*xy[-1], marker="*" if record.success else "s", color=colour, markersize=9,
                  markeredgecolor="black", markeredgewidth=0.5)
        if hits:
            hit = np.asarray(hits)
            axes.plot(hit[:, 0], hit[:, 1], linestyle="none", marker="x", color="#d62728",
                      markersize=6, markeredgewidth=1.6)
    axes.set_xlim(0.0, size)
    axes.set_ylim(0.0, size)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_title(title, fontsize=10)
    legend = axes.legend(
        loc="upper center", bbox_to_anchor=(0.5, -0.09), fontsize=7.5, frameon=False,
        title="orange: the safety margin (the vehicle's centre pays cost inside it)\n"
        "o start, * goal reached, square: not reached, red x: a collision",
        title_fontsize=7.5,
    )
    legend.get_title().set_color("#555555")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, bbox_inches="tight", pad_inches=0.1)


def _same_episode(a: Any, b: Any) -> bool:
    return (a.episode_return, a.episode_cost, a.length, a.violation_steps, a.success,
            a.collisions) == (b.episode_return, b.episode_cost, b.length, b.violation_steps,
                              b.success, b.collisions)
