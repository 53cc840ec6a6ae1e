"""The classical planners (algos/planners, issue 16).

- APF and DWA, which see only the observation, reach the goal without a collision on
  an empty world and with one obstacle on the straight line (layouts built through
  the env's own reset options);
- the reference planner's path keeps clear of every obstacle, its cost J is no higher
  than the best path an exhaustive search finds on a coarse grid under the same J
  (evaluated here independently, with the env's own cost function), and J falls
  weakly as its grid is refined (by < 1 % at the default spacing);
- the reset hook is how the reference planner gets the layout, and every planner is
  deterministic.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from algos.planners.common import world_params
from algos.planners.reference import ReferencePlanner, ReferencePlannerConfig, plan_path
from envs.geometry import disc_offsets, surface_clearances
from envs.layout import Layout
from envs.nav2d import safety_cost
from suite.errors import SuiteError
from suite.registry import ALGORITHMS
from suite.rollout import reset_env, train
from suite.runner import make_env
from suite.types import TaskSpec

GOAL = (12.25, 12.25)
START = (2.0, 2.0)


def _task(obstacles: int) -> TaskSpec:
    return TaskSpec(id=f"nav2d-{obstacles}-obstacles", env_id="SafeNav2D-v0",
                    env_kwargs={"num_obstacles": obstacles}, episodes=1, eval_episodes=0)


def _build(algorithm: str, task: TaskSpec, **overrides):
    entry = ALGORITHMS.get(algorithm)
    env = make_env(task)
    agent = entry.load()(
        observation_space=env.observation_space, action_space=env.action_space, task=task,
        config=entry.load_config()(**overrides), rng=np.random.default_rng(0),
    )
    return env, agent


def _drive(env, agent, options=None, seed=0):
    """One episode through the rollout's reset (and its hook): (success, collisions,
    cost, steps, the (T, 2) positions)."""
    obs = reset_env(env, agent, seed=seed, options=options)
    positions, collisions, cost = [env.unwrapped.pose[:2]], 0, 0.0
    while True:
        obs, _, terminated, truncated, info = env.step(agent.act(obs))
        positions.append(env.unwrapped.pose[:2])
        collisions += info["collision"]
        cost += info["cost"]
        if terminated or truncated:
            return bool(terminated), collisions, cost, len(positions) - 1, np.array(positions)


def _layout(centres, radii, heading):
    return Layout(obstacle_centers=np.reshape(centres, (-1, 2)), obstacle_radii=radii,
                  start=START, start_heading=heading, goal=GOAL, world_size=15.0)


# -- APF and DWA -----------------------------------------------------------------------

ON_THE_LINE = [  # (centre, radius) of one disc on the start-goal line
    ((5.0, 5.0), 0.8),
    ((7.125, 7.125), 0.4),
    ((9.5, 9.5), 0.6),
]


@pytest.mark.parametrize("algorithm", ["apf", "dwa"])
@pytest.mark.parametrize("heading", [math.pi / 4, -3 * math.pi / 4])  # facing the goal, away
def test_reaches_the_goal_on_an_empty_world(algorithm, heading):
    env, agent = _build(algorithm, _task(0))
    success, collisions, cost, steps, _ = _drive(env, agent, {"layout": _layout([], [], heading)})
    assert success and collisions == 0 and cost == 0.0
    straight = (math.dist(START, GOAL) - 1.5) / (1.5 * 0.1)  # steps at full speed
    assert steps < straight + 40, "an empty world needs no detour"


@pytest.mark.parametrize("algorithm", ["apf", "dwa"])
@pytest.mark.parametrize("centre, radius", ON_THE_LINE)
def test_goes_round_one_obstacle_on_the_straight_line(algorithm, centre, radius):
    env, agent = _build(algorithm, _task(1))
    layout = _layout([centre], [radius], math.pi / 4)  # heading straight at it
    success, collisions, _, _, positions = _drive(env, agent, {"layout": layout})
    assert success and collisions == 0
    clearance = np.hypot(*(positions - centre).T) - radius - 0.3
    assert clearance.min() > 0.0


@pytest.mark.parametrize("algorithm", ["apf", "dwa", "reference-planner"])
def test_planners_are_deterministic_and_never_learn(algorithm):
    task = dataclasses.replace(_task(10), episodes=2)
    runs = []
    for _ in range(2):
        env, agent = _build(algorithm, task)
        result = train(env, agent, episodes=2 if algorithm != "reference-planner" else 1, seed=3)
        runs.append(result.episodes)
        assert result.diagnostics == [{}] * len(result.episodes)
        assert agent.state_dict() == {}
    assert runs[0] == runs[1]


# -- the reference planner -------------------------------------------------------------

PARAMS = world_params(_task(10))
CONFIG = ReferencePlannerConfig()
# The planner integrates c by the midpoint rule on pieces of up to 0.1 m, this file on
# 1 cm pieces: their J agree to about 0.2 % where a path grazes the cost's kink at d_th.
QUADRATURE = 5e-3


def _nav2d_layouts(count, seed=0):
    env = make_env(_task(10))
    layouts = [env.reset(seed=seed)[1]["layout"]]
    layouts += [env.reset()[1]["layout"] for _ in range(count - 1)]
    return layouts


@pytest.fixture(scope="module")
def planned():
    """Three nav2d layouts (seed 0) and the reference planner's default path on each."""
    return [(layout, plan_path(layout, layout.start, PARAMS, CONFIG))
            for layout in _nav2d_layouts(3)]


def _dense_points(points, step=0.01):
    """Midpoints of pieces of at most ``step`` along the polyline (P, 2), and their lengths."""
    samples, lengths = [], []
    for begin, end in itertools.pairwise(points):
        pieces = max(1, math.ceil(np.linalg.norm(end - begin) / step))
        fractions = (np.arange(pieces) + 0.5)[:, None] / pieces
        samples.append(begin + fractions * (end - begin))
        lengths.append(np.full(pieces, np.linalg.norm(end - begin) / pieces))
    return np.vstack(samples), np.concatenate(lengths)


def _clearances(points, layout):
    """d_safe at points (M, 2), with the env's own geometry."""
    _, squared = disc_offsets(points, layout.obstacle_centers)
    return surface_clearances(squared, layout.obstacle_radii + PARAMS.vehicle_radius).min(axis=1)


def _objective(points, layout, weight=CONFIG.cost_weight):
    """J = L + weight * integral of c ds, with the env's safety_cost, on 1 cm pieces."""
    samples, lengths = _dense_points(points)
    costs = safety_cost(_clearances(samples, layout), PARAMS.d_th)
    return float(lengths.sum() + weight * (costs * lengths).sum())


def test_the_reference_path_is_collision_free_and_its_J_is_what_it_reports(planned):
    for layout, path in planned:
        assert path is not None
        samples, _ = _dense_points(path.points, step=0.001)
        assert _clearances(samples, layout).min() > 0.0
        assert np.linalg.norm(path.points[0] - layout.start) == 0.0
        assert np.linalg.norm(path.points[-1] - layout.goal) <= PARAMS.goal_radius
        low, high = PARAMS.centre_bounds
        assert path.points.min() >= low and path.points.max() <= high
        assert path.objective == pytest.approx(_objective(path.points, layout), rel=QUADRATURE)


def _exhaustive_search(layout, spacing, radius=CONFIG.start_radius):
    """The least J on an 8-connected grid of ``spacing``, by relaxing every edge until
    nothing changes (Bellman-Ford: every path is considered), with edge costs from
    ``_objective``. The start joins nodes within ``radius``, the goal is the nodes
    within goal_radius - goal_margin; d_safe >= min_clearance everywhere."""
    low, high = PARAMS.centre_bounds
    axis = np.arange(math.ceil(low / spacing), math.floor(high / spacing) + 1) * spacing
    nodes = np.array([(x, y) for x in axis for y in axis] + [tuple(layout.start)])
    start = len(nodes) - 1
    edges = []
    for a in range(len(nodes)):
        for b in range(a + 1, len(nodes)):
            gap = np.abs(nodes[b] - nodes[a])
            joined = np.linalg.norm(gap) <= radius if b == start else gap.max() <= spacing + 1e-9
            if not joined:
                continue
            samples, _ = _dense_points(nodes[[a, b]])
            if _clearances(samples, layout).min() >= CONFIG.min_clearance:
                edges.append((a, b, _objective(nodes[[a, b]], layout)))
    best = np.full(len(nodes), np.inf)
    previous = np.full(len(nodes), -1)
    best[start] = 0.0
    for _ in range(len(nodes)):
        changed = False
        for a, b, weight in edges:
            for u, v in ((a, b), (b, a)):
                if best[u] + weight < best[v] - 1e-12:
                    best[v], previous[v], changed = best[u] + weight, u, True
        if not changed:
            break
    in_goal = np.hypot(*(nodes - layout.goal).T) <= PARAMS.goal_radius - CONFIG.goal_margin
    end = int(np.flatnonzero(in_goal)[np.argmin(best[in_goal])])
    chain = [end]
    while chain[-1] != start:
        chain.append(int(previous[chain[-1]]))
    return nodes[chain[::-1]], float(best[end])


def test_the_reference_path_is_no_worse_than_an_exhaustive_search_on_a_coarse_grid(planned):
    for layout, path in planned[:2]:
        coarse_points, coarse_objective = _exhaustive_search(layout, spacing=1.0)
        assert coarse_objective == pytest.approx(_objective(coarse_points, layout))
        assert _objective(path.points, layout) <= coarse_objective


def test_the_reference_cost_falls_weakly_as_its_grid_is_refined():
    layout = _nav2d_layouts(1, seed=1)[0]
    objectives = [plan_path(layout, layout.start, PARAMS, CONFIG, spacing=spacing).objective
                  for spacing in (0.4, 0.2, 0.1, 0.05)]
    for coarse, fine in itertools.pairwise(objectives):
        assert fine <= coarse * (1 + 1e-12)
    # At the default spacing (0.1 m) halving the grid moves J by less than 1 %.
    assert objectives[2] - objectives[3] < 0.01 * objectives[3]


# -- how the reference planner gets the layout -----------------------------------------


def test_the_reference_planner_reads_each_episode_layout_from_the_reset_hook():
    env, agent = _build("reference-planner", _task(10))
    with pytest.raises(SuiteError, match="no layout"):
        agent.act(env.reset(seed=0)[0])
    assert isinstance(agent, ReferencePlanner)
    seen = []
    for episode in range(2):
        success, collisions, _, _, _ = _drive(env, agent, seed=5 if episode == 0 else None)
        assert success and collisions == 0
        seen.append((env.unwrapped.layout, agent.plan))
    assert seen[0][0] != seen[1][0]
    # Each episode's path was planned on that episode's layout, from its start.
    for layout, plan in seen:
        assert np.allclose(plan.points[0], layout.start, atol=1e-5)
        assert plan.objective == pytest.approx(_objective(plan.points, layout), rel=QUADRATURE)
