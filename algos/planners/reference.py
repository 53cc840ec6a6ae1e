"""The privileged reference planner: the least-cost path of the task's own cost, tracked
by pure pursuit. The suite's estimate of the optimum a learner could reach on a layout.

**What it reads.** Unlike every other agent it sees the layout: the rollout hands it
each reset's ``info`` (``suite.types.ResetObserver``), whose ``layout`` holds the
obstacle discs and the goal. Its pose comes from the observation, like anyone's.

**The path** minimises, over paths from the vehicle's position to the goal region,

    J(path) = L + lambda * integral of c ds,

L the length, c the task's safety cost at each point of the path (SPEC 2.1:
c = clip(1 - d_safe / d_th, 0, 1), d_safe the clearance from the vehicle disc to the
nearest obstacle, walls excluded) and lambda = ``cost_weight``. At full speed an
episode spends one step per v_max dt metres, so J / (v_max dt) is the episode's
steps plus lambda times its episode cost: lambda is the number of steps one unit of
episode cost is worth. Paths must keep d_safe >= ``min_clearance`` everywhere and the
centre inside the wall clamp [r, W - r]^2.

**The grid.** Nodes at (i h, j h) (h = ``grid_spacing``) inside the clamp box with
d_safe >= ``min_clearance``; each node joins the nodes (i + a, j + b) with
max(|a|, |b|) <= ``neighbourhood`` and gcd(a, b) = 1 by straight edges (24 directions
at the default 4: a straight line off every direction by less than 7 degrees, whose
grid path is at most 1 / cos(7 deg) - 1 = 0.76 % longer). An edge's cost is its
length plus lambda times the midpoint-rule integral of c over ``pieces`` equal pieces,
pieces = q max(|a|, |b|), q = the power of two that makes a piece at most
``quadrature_step`` long; it is admissible when every piece's midpoint is. The
vehicle's position joins every node within ``start_radius``; the goal region is every
node within goal_radius - ``goal_margin`` of the goal. Dijkstra's algorithm
(``scipy.sparse.csgraph``) gives the least J.

Halving h keeps every node and edge (an edge of the coarse grid is two collinear edges
of the fine one, with the same quadrature points, q halving as h does) and the start
and goal sets, so the fine grid's optimum is never worse: J falls weakly as the grid
is refined (tested). At the default h = 0.1 m halving the grid changes J by well
under 1 % (measured in tests/algos/test_planners.py).

**The tracking.** Pure pursuit (Coulter 1992) along the path: the target is the first
path point at least ``lookahead`` from the vehicle beyond its progress (the goal
itself past the path's end); with alpha its bearing from the heading, the vehicle
turns on the spot when |alpha| > ``turn_in_place_angle``, else it drives the arc
through the target, curvature k = 2 sin(alpha) / D (D the distance to the target), at
v = v_max, slowed to w_max / |k| where the arc needs more than w_max. All commands lie
within the unicycle's limits (SPEC 2.1).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from algos.planners.common import Planner, action_for, check_positive, decode, world_params
from envs.layout import Layout
from envs.nav2d import SafeNav2DParams
from suite.errors import ConfigError, SuiteError
from suite.types import TaskSpec

# The tracked polyline is resampled to points this far apart (metres).
_TRACK_SPACING = 0.05
# Progress along the path moves at most this far (metres of path) per step: the
# nearest point is looked for only there, so a path passing near itself is not cut.
_PROGRESS_WINDOW = 1.0


@dataclass(frozen=True)
class ReferencePlannerConfig:
    """The cost functional, its grid and the tracker (module docstring). Defaults **[ours]**."""

    # lambda in J = L + lambda * integral of c ds: one unit of episode cost is worth
    # lambda steps at full speed. 20 (3 m of path per unit) makes cost the aim and length
    # the tie-break; a larger lambda changes the measured cost little (see the report).
    cost_weight: float = 20.0
    grid_spacing: float = 0.1  # h, metres
    neighbourhood: int = 4  # edges to (i + a, j + b), max(|a|, |b|) <= n, gcd(a, b) = 1
    quadrature_step: float = 0.1  # metres: the longest midpoint-rule piece of an edge
    min_clearance: float = 0.05  # metres of d_safe the path keeps everywhere
    start_radius: float = 0.75  # metres: the vehicle joins every node this close
    goal_margin: float = 0.1  # metres: the path ends this far inside the goal disc
    lookahead: float = 0.5  # pure pursuit's look-ahead distance, metres
    turn_in_place_angle: float = math.pi / 3  # beyond this bearing to the target: v = 0

    def __post_init__(self) -> None:
        check_positive(
            self, "cost_weight", "grid_spacing", "quadrature_step", "min_clearance",
            "start_radius", "goal_margin", "lookahead", "turn_in_place_angle",
        )
        if not (isinstance(self.neighbourhood, int) and self.neighbourhood >= 1):
            raise ValueError(f"neighbourhood must be an integer >= 1, got {self.neighbourhood}")


class PlannedPath(NamedTuple):
    """A path and its terms of J: points (P, 2) from the start to the goal region."""

    points: np.ndarray
    length: float  # L, metres
    cost_integral: float  # integral of c ds, metres
    objective: float  # J = L + lambda * cost_integral


# -- the cost along a path -------------------------------------------------------------


def clearances_and_costs(
    points: np.ndarray, layout: Layout, params: SafeNav2DParams
) -> tuple[np.ndarray, np.ndarray]:
    """d_safe (...) and the task's cost c (...) of the vehicle centred at points (..., 2)
    (SPEC 2.1: walls excluded; inf and 0 with no obstacles)."""
    x, y = points[..., 0], points[..., 1]
    nearest = np.full(x.shape, np.inf)  # least centre distance minus radius so far
    # One obstacle at a time: no (..., K, 2) temporaries (these calls see millions of points).
    for (centre_x, centre_y), radius in zip(layout.obstacle_centers.tolist(),
                                            layout.obstacle_radii.tolist()):
        distance = np.hypot(x - centre_x, y - centre_y)
        distance -= radius
        np.minimum(nearest, distance, out=nearest)
    d_safe = nearest - params.vehicle_radius
    return d_safe, np.clip(1.0 - d_safe / params.d_th, 0.0, 1.0)


def primitive_offsets(neighbourhood: int) -> np.ndarray:
    """(E, 2) integer steps (a, b), max(|a|, |b|) <= n, gcd(a, b) = 1, one of each +- pair
    (a > 0, or a = 0 and b > 0): the undirected edge directions of the grid."""
    steps = [
        (a, b)
        for a in range(neighbourhood + 1)
        for b in range(-neighbourhood, neighbourhood + 1)
        if (a > 0 or b > 0) and math.gcd(a, b) == 1
    ]
    return np.array(steps, dtype=np.int64)


def pieces_per_step(spacing: float, quadrature_step: float) -> int:
    """q: the power of two (>= 1) that splits one grid step h into pieces <= the step."""
    return 1 << max(0, math.ceil(math.log2(spacing / quadrature_step) - 1e-12))


def segment_terms(
    starts: np.ndarray, ends: np.ndarray, pieces: int, layout: Layout,
    params: SafeNav2DParams, min_clearance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Length (E,), midpoint-rule integral of c (E,) and admissibility (E,) of straight
    segments starts -> ends (E, 2), each cut into ``pieces`` equal pieces."""
    fractions = (np.arange(pieces) + 0.5) / pieces  # (m,)
    delta = ends - starts  # (E, 2)
    midpoints = starts[:, None, :] + fractions[None, :, None] * delta[:, None, :]  # (E, m, 2)
    d_safe, cost = clearances_and_costs(midpoints, layout, params)  # (E, m)
    lengths = np.hypot(delta[:, 0], delta[:, 1])
    return lengths, cost.sum(axis=1) * (lengths / pieces), (d_safe >= min_clearance).all(axis=1)


# -- the grid and its least-cost path --------------------------------------------------


def plan_path(
    layout: Layout, start: np.ndarray, params: SafeNav2DParams,
    config: ReferencePlannerConfig, spacing: float | None = None,
) -> PlannedPath | None:
    """The least-J path from ``start`` (2,) to the goal region on the grid of the module
    docstring (``spacing`` overrides ``config.grid_spacing``), or None if the goal region
    cannot be reached."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    h = config.grid_spacing if spacing is None else spacing
    weight, clearance = config.cost_weight, config.min_clearance
    low, high = params.centre_bounds
    first, last = math.ceil(low / h - 1e-9), math.floor(high / h + 1e-9)
    index = np.arange(first, last + 1)  # grid indices along each axis
    side = len(index)
    grid_i, grid_j = np.meshgrid(index, index, indexing="ij")  # (side, side)
    nodes = np.stack((grid_i * h, grid_j * h), axis=-1).reshape(-1, 2)  # (N, 2)
    node_clearance, _ = clearances_and_costs(nodes, layout, params)
    free = (node_clearance >= clearance).reshape(side, side)
    numbers = np.arange(side * side).reshape(side, side)
    q = pieces_per_step(h, config.quadrature_step)

    rows, cols, weights = [], [], []
    for a, b in primitive_offsets(config.neighbourhood):
        # Sources (i, j) whose neighbour (i + a, j + b) lies on the grid, both free.
        i0, i1 = max(0, -a), side - max(0, a)
        j0, j1 = max(0, -b), side - max(0, b)
        both = free[i0:i1, j0:j1] & free[i0 + a:i1 + a, j0 + b:j1 + b]
        sources = numbers[i0:i1, j0:j1][both]
        targets = numbers[i0 + a:i1 + a, j0 + b:j1 + b][both]
        if not len(sources):
            continue
        lengths, integrals, ok = segment_terms(
            nodes[sources], nodes[targets], q * max(abs(a), abs(b)), layout, params, clearance
        )
        rows.append(sources[ok])
        cols.append(targets[ok])
        weights.append(lengths[ok] + weight * integrals[ok])

    # The start joins every free node within start_radius by a straight segment, cut
    # into pieces of at most quadrature_step (the same pieces whatever the grid).
    start = np.asarray(start, dtype=np.float64).reshape(2)
    start_node = side * side
    near = np.flatnonzero(
        free.ravel() & (np.hypot(*(nodes - start).T) <= config.start_radius)
    )
    for node in near:
        segment = np.linalg.norm(nodes[node] - start)
        pieces = max(1, math.ceil(segment / config.quadrature_step))
        length, integral, ok = segment_terms(
            start[None], nodes[node][None], pieces, layout, params, clearance
        )
        if ok[0]:
            rows.append(np.array([start_node]))
            cols.append(np.array([node]))
            weights.append(length + weight * integral)

    goal = np.asarray(layout.goal, dtype=np.float64)
    goal_nodes = np.flatnonzero(
        free.ravel() & (np.hypot(*(nodes - goal).T) <= params.goal_radius - config.goal_margin)
    )
    if not len(goal_nodes):
        return None
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
        shape=(start_node + 1, start_node + 1),
    ).tocsr()
    distances, predecessors = dijkstra(
        graph, directed=False, indices=start_node, return_predecessors=True
    )
    reached = distances[goal_nodes]
    if not np.isfinite(reached).any():
        return None
    end = int(goal_nodes[np.argmin(reached)])  # the first of equal optima: deterministic
    chain = [end]
    while chain[-1] != start_node:
        chain.append(int(predecessors[chain[-1]]))
    chain.reverse()
    points = np.vstack([start[None], nodes[chain[1:]]])
    # J's two terms, from the path's own segments with the pieces the graph used.
    length, integral = 0.0, 0.0
    for number, (begin, finish) in enumerate(itertools.pairwise(points)):
        if number == 0:
            pieces = max(1, math.ceil(np.linalg.norm(finish - begin) / config.quadrature_step))
        else:
            pieces = q * int(np.abs(np.rint((finish - begin) / h)).max())
        segment, cost, _ = segment_terms(
            begin[None], finish[None], pieces, layout, params, clearance
        )
        length, integral = length + float(segment[0]), integral + float(cost[0])
    return PlannedPath(points, length, integral, length + weight * integral)


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """(P', 2) the polyline through ``points`` (P, 2) with vertices at most ``spacing``
    apart (every original vertex kept)."""
    pieces = [points[:1]]
    for start, end in itertools.pairwise(points):
        count = max(1, math.ceil(np.linalg.norm(end - start) / spacing))
        fractions = np.arange(1, count + 1)[:, None] / count
        pieces.append(start + fractions * (end - start))
    return np.vstack(pieces)


# -- pure pursuit ----------------------------------------------------------------------


def pursuit_command(
    x: float, y: float, heading: float, target: np.ndarray, params: SafeNav2DParams,
    turn_in_place_angle: float,
) -> tuple[float, float]:
    """(v, w) towards ``target`` (2,) by pure pursuit (module docstring), within
    [0, v_max] x [-w_max, w_max]."""
    dx, dy = float(target[0]) - x, float(target[1]) - y
    distance = math.hypot(dx, dy)
    alpha = (math.atan2(dy, dx) - heading + math.pi) % (2.0 * math.pi) - math.pi
    if abs(alpha) > turn_in_place_angle or distance == 0.0:
        # Turn on the spot, no further than the bearing (no overshoot within the step).
        turn = min(abs(alpha) / params.dt, params.w_max)
        return 0.0, math.copysign(turn, alpha)
    curvature = 2.0 * math.sin(alpha) / distance
    speed = params.v_max
    if abs(curvature) * speed > params.w_max:
        speed = params.w_max / abs(curvature)
    return speed, speed * curvature


class ReferencePlanner(Planner):
    """``reference-planner``: at each episode's first step, the least-J path from the
    vehicle's position (:func:`plan_path`), then pure pursuit along it."""

    Config = ReferencePlannerConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.spaces.Box,
        task: TaskSpec,
        config: ReferencePlannerConfig,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.params = world_params(task)
        self._layout: Layout | None = None
        self.plan: PlannedPath | None = None  # this episode's path, once planned
        self._track: np.ndarray | None = None  # (P, 2) the path resampled, then the goal
        self._progress = 0  # index into _track of the nearest point so far

    def observe_reset(self, info: Mapping[str, Any]) -> None:
        """suite.types.ResetObserver: a new episode; its layout replaces the last."""
        layout = info.get("layout")
        if not isinstance(layout, Layout):
            raise ConfigError(
                "the reference planner reads the layout from the env's reset info "
                "(info['layout'], an envs.layout.Layout, as the SafeNav2D family gives it); "
                f"this env's reset info has {sorted(info)}"
            )
        self._layout, self.plan, self._track, self._progress = layout, None, None, 0

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        if self._layout is None:
            raise SuiteError(
                "the reference planner has no layout: it must be driven by suite.rollout "
                "(train or evaluate), which hands it each reset's info (observe_reset)"
            )
        params, config = self.params, self.config
        seen = decode(obs, params)
        position = np.array((seen.x, seen.y))
        if self._track is None:
            self._start_episode(position)
        track = self._track
        # Progress: the nearest track point within the window ahead of the last one.
        window = self._progress + int(_PROGRESS_WINDOW / _TRACK_SPACING) + 1
        ahead = track[self._progress:window]
        gaps = np.hypot(*(ahead - position).T)
        self._progress += int(np.argmin(gaps))
        beyond = np.hypot(*(track[self._progress:] - position).T) >= config.lookahead
        target = track[self._progress + int(np.argmax(beyond))] if beyond.any() else track[-1]
        speed, turn = pursuit_command(
            seen.x, seen.y, seen.heading, target, params, config.turn_in_place_angle
        )
        return action_for(speed, turn, params)

    def _start_episode(self, position: np.ndarray) -> None:
        goal = np.asarray(self._layout.goal, dtype=np.float64)
        self.plan = plan_path(self._layout, position, self.params, self.config)
        # No path (the goal region walled off by touching obstacles, never seen on
        # SafeNav2D's layouts): head straight for the goal.
        points = self.plan.points if self.plan is not None else position[None]
        self._track = np.vstack([resample(points, _TRACK_SPACING), goal[None]])
        self._progress = 0
