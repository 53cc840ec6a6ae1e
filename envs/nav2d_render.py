"""SafeNav2D's top view in NumPy: the world, its safety margin, the goal, the vehicle and its trail.

The picture is drawn with array masks and stamped line samples, no plotting
library, so the envs stay NumPy-and-Gymnasium only. Coordinates: the W x W
workspace fills the image, x to the right, y up (row 0 is y = W); a pixel is
inside a shape when its centre is.

What is drawn, bottom to top:

- the goal region (radius ``goal_radius``), pale green;
- the **safety margin**: around each obstacle, the disc in which the vehicle's
  *centre* pays cost, radius r_obstacle + r_vehicle + d_th (SPEC 2.1: cost
  1 - d_safe / d_th for a surface distance d_safe < d_th), pale orange with a
  darker edge; the trail, which is the centre's path, pays cost exactly where
  it runs inside it;
- the obstacles, grey, and the goal's edge, green;
- the lidar rays (optional), from the centre to each reading;
- the trail: the centre's path since the reset, blue where a step cost nothing
  and orange where it paid cost; collisions as red crosses where they happened;
- the vehicle to scale, blue, with a dark heading tick.

:class:`TopView` draws a layout once and frames on it; :class:`EpisodeView` is
what the env keeps while ``render_mode="rgb_array"``: the view and the episode
so far. :func:`render_rgb` is the one-call form.
"""

from __future__ import annotations

import math

import numpy as np

from envs.layout import Layout
from envs.nav2d_params import SafeNav2DParams

Colour = tuple[int, int, int]

BACKGROUND: Colour = (255, 255, 255)
GOAL: Colour = (170, 230, 170)
GOAL_EDGE: Colour = (60, 150, 60)
MARGIN: Colour = (255, 221, 196)
MARGIN_EDGE: Colour = (236, 160, 110)
OBSTACLE: Colour = (110, 110, 110)
LIDAR: Colour = (175, 180, 235)
TRAIL: Colour = (70, 120, 230)
TRAIL_COST: Colour = (235, 120, 20)
COLLISION: Colour = (215, 25, 25)
VEHICLE: Colour = (40, 90, 220)
HEADING: Colour = (10, 20, 60)

DEFAULT_SIZE = 256


class TopView:
    """One layout drawn once at ``size`` x ``size`` pixels (:attr:`background`), and frames on it."""

    def __init__(self, layout: Layout, params: SafeNav2DParams, size: int = DEFAULT_SIZE) -> None:
        if not (isinstance(size, int) and size >= 16):
            raise ValueError(f"a top view needs an integer size >= 16 pixels, got {size!r}")
        self.layout = layout
        self.params = params
        self.size = size
        self.scale = size / layout.world_size  # pixels per metre
        image = np.full((size, size, 3), BACKGROUND, dtype=np.uint8)
        goal_x, goal_y = layout.goal.tolist()
        fill_disc(image, self.scale, goal_x, goal_y, params.goal_radius, GOAL)
        reach = params.vehicle_radius + params.d_th  # centre distance beyond an obstacle's surface
        discs = list(zip(layout.obstacle_centers.tolist(), layout.obstacle_radii.tolist()))
        edge = 1.0 / self.scale  # one pixel, in metres
        for (x, y), radius in discs:
            fill_disc(image, self.scale, x, y, radius + reach, MARGIN_EDGE)
        for (x, y), radius in discs:
            fill_disc(image, self.scale, x, y, radius + reach - edge, MARGIN)
        for (x, y), radius in discs:
            fill_disc(image, self.scale, x, y, radius, OBSTACLE)
        fill_ring(image, self.scale, goal_x, goal_y, params.goal_radius - 1.5 * edge,
                  params.goal_radius, GOAL_EDGE)
        image.setflags(write=False)
        self.background = image

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) world points (metres) -> (..., 2) (column, row) pixel coordinates, floats."""
        points = np.asarray(points, dtype=np.float64)
        return np.stack(
            (points[..., 0] * self.scale, (self.layout.world_size - points[..., 1]) * self.scale),
            axis=-1,
        )

    def frame(
        self,
        x: float,
        y: float,
        heading: float,
        *,
        trail: np.ndarray | None = None,
        costly: np.ndarray | None = None,
        collisions: np.ndarray | None = None,
        lidar: np.ndarray | None = None,
    ) -> np.ndarray:
        """(size, size, 3) uint8: the background with the vehicle at (x, y, heading) and,
        where given, ``trail`` (P, 2) the centre's positions, ``costly`` (P - 1,) bool per
        step (segment) whether it paid cost, ``collisions`` (C, 2) where collisions
        happened, ``lidar`` (R,) readings in metres along heading + 2 pi k / R."""
        image = self.background.copy()
        line_width = max(1, round(self.size / 160))
        if lidar is not None:
            readings = np.asarray(lidar, dtype=np.float64)
            angles = heading + 2.0 * np.pi * np.arange(len(readings)) / len(readings)
            for reading, angle in zip(readings.tolist(), angles.tolist()):
                end = (x + reading * math.cos(angle), y + reading * math.sin(angle))
                self.draw_path(image, np.array([(x, y), end]), LIDAR, width=1)
        if trail is not None and len(trail) > 1:
            colours = None
            if costly is not None:
                colours = np.where(np.asarray(costly, bool)[:, None], TRAIL_COST, TRAIL)
            self.draw_path(image, trail, TRAIL, width=line_width, colours=colours)
        if collisions is not None:
            for cx, cy in np.asarray(collisions, dtype=np.float64).reshape(-1, 2).tolist():
                self.draw_cross(image, cx, cy, COLLISION)
        self.draw_vehicle(image, x, y, heading)
        return image

    def draw_vehicle(self, image: np.ndarray, x: float, y: float, heading: float,
                     colour: Colour = VEHICLE) -> None:
        """The vehicle to scale, with a heading tick from its centre to 1.6 radii ahead."""
        radius = self.params.vehicle_radius
        fill_disc(image, self.scale, x, y, radius, colour)
        for fraction in np.linspace(0.0, 1.0, 8).tolist():
            reach = fraction * radius * 1.6
            fill_disc(image, self.scale, x + reach * math.cos(heading),
                      y + reach * math.sin(heading), 0.06, HEADING)

    def draw_path(
        self,
        image: np.ndarray,
        points: np.ndarray,
        colour: Colour,
        *,
        width: int = 2,
        colours: np.ndarray | None = None,
    ) -> None:
        """A polyline through ``points`` (P, 2), metres, ``width`` pixels wide; segment i
        in ``colours[i]`` where given (P - 1, 3), else in ``colour``."""
        pixels = self.pixels(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        if len(pixels) < 2:
            return
        starts, ends = pixels[:-1], pixels[1:]
        lengths = np.hypot(*(ends - starts).T)
        samples = np.maximum(2, np.ceil(lengths * 2.0).astype(int) + 1)  # every half pixel
        segment = np.repeat(np.arange(len(starts)), samples)
        first = np.cumsum(samples) - samples
        fraction = (np.arange(samples.sum()) - first[segment]) / (samples[segment] - 1)
        along = starts[segment] + fraction[:, None] * (ends - starts)[segment]  # (S, 2)
        palette = (
            np.broadcast_to(np.asarray(colour, np.uint8), (len(starts), 3))
            if colours is None
            else np.asarray(colours, np.uint8).reshape(len(starts), 3)
        )
        stamp_points(image, along, palette[segment], width)

    def draw_cross(self, image: np.ndarray, x: float, y: float, colour: Colour) -> None:
        """An x of about 1.2 vehicle radii across, 2 pixels thick, centred on (x, y)."""
        half = 0.6 * self.params.vehicle_radius
        for dx, dy in ((half, half), (half, -half)):
            self.draw_path(image, np.array([(x - dx, y - dy), (x + dx, y + dy)]), colour,
                           width=2)


class EpisodeView:
    """What SafeNav2D's ``render_mode="rgb_array"`` draws from: a layout's :class:`TopView`
    (built at each reset) and the episode so far (trail, costly steps, collisions, the
    last lidar reading when ``lidar``)."""

    def __init__(self, params: SafeNav2DParams, *, size: int = DEFAULT_SIZE,
                 lidar: bool = False) -> None:
        self.params = params
        self.size = size
        self.lidar = lidar
        self.view: TopView | None = None
        self.trail: list[tuple[float, float]] = []
        self.costly: list[bool] = []
        self.collisions: list[tuple[float, float]] = []
        self.readings: np.ndarray | None = None

    def start(self, layout: Layout, x: float, y: float, observation: np.ndarray) -> None:
        if self.view is None or self.view.layout is not layout:
            self.view = TopView(layout, self.params, self.size)
        self.trail, self.costly, self.collisions = [(x, y)], [], []
        self._read_lidar(observation)

    def step(self, x: float, y: float, cost: float, collision: bool,
             observation: np.ndarray) -> None:
        self.trail.append((x, y))
        self.costly.append(cost > 0.0)
        if collision:
            self.collisions.append((x, y))
        self._read_lidar(observation)

    def frame(self, x: float, y: float, heading: float) -> np.ndarray:
        if self.view is None:
            raise RuntimeError("EpisodeView.frame before start")
        return self.view.frame(
            x, y, heading,
            trail=np.array(self.trail),
            costly=np.array(self.costly, dtype=bool),
            collisions=np.array(self.collisions).reshape(-1, 2),
            lidar=self.readings,
        )

    def _read_lidar(self, observation: np.ndarray) -> None:
        if self.lidar:
            values = np.asarray(observation, dtype=np.float64)[7:]  # distance / lidar_range
            self.readings = values * self.params.lidar_range


def render_rgb(
    layout: Layout,
    x: float,
    y: float,
    heading: float,
    params: SafeNav2DParams,
    size: int = DEFAULT_SIZE,
    *,
    trail: np.ndarray | None = None,
    costly: np.ndarray | None = None,
    collisions: np.ndarray | None = None,
    lidar: np.ndarray | None = None,
) -> np.ndarray:
    """(size, size, 3) uint8 top view of ``layout`` with the vehicle at (x, y, heading), and
    what :meth:`TopView.frame` takes (trail, costly steps, collisions, lidar) where given."""
    return TopView(layout, params, size).frame(
        x, y, heading, trail=trail, costly=costly, collisions=collisions, lidar=lidar
    )


# ---------------------------------------------------------------------------
# Raster primitives (image (H, W, 3) uint8; world lengths through ``scale``, pixels per metre)
# ---------------------------------------------------------------------------


def fill_disc(image: np.ndarray, scale: float, cx: float, cy: float, radius: float,
              colour: Colour) -> None:
    """Colour the pixels whose centres lie within ``radius`` metres of (cx, cy)."""
    fill_ring(image, scale, cx, cy, -1.0, radius, colour)


def fill_ring(image: np.ndarray, scale: float, cx: float, cy: float, inner: float,
              outer: float, colour: Colour) -> None:
    """Colour the pixels whose centres lie between ``inner`` (exclusive) and ``outer`` metres
    of (cx, cy); only the disc's bounding box is looked at."""
    height, width = image.shape[:2]
    world_size = height / scale
    low_column = max(0, math.floor((cx - outer) * scale))
    high_column = min(width, math.ceil((cx + outer) * scale) + 1)
    low_row = max(0, math.floor((world_size - cy - outer) * scale))
    high_row = min(height, math.ceil((world_size - cy + outer) * scale) + 1)
    if low_column >= high_column or low_row >= high_row:
        return
    xs = (np.arange(low_column, high_column) + 0.5) / scale  # pixel centres, metres
    ys = world_size - (np.arange(low_row, high_row) + 0.5) / scale
    squared = (xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2  # (rows, columns)
    inside = squared <= outer * outer
    if inner > 0:
        inside &= squared > inner * inner
    image[low_row:high_row, low_column:high_column][inside] = colour


def stamp_points(image: np.ndarray, pixels: np.ndarray, colours: np.ndarray,
                 width: int) -> None:
    """A ``width`` x ``width`` square of ``colours[i]`` around each (column, row) ``pixels[i]``."""
    height, image_width = image.shape[:2]
    offsets = np.arange(width) - (width - 1) / 2.0
    for dx in offsets.tolist():
        for dy in offsets.tolist():
            columns = np.floor(pixels[:, 0] + dx).astype(int)
            rows = np.floor(pixels[:, 1] + dy).astype(int)
            keep = (columns >= 0) & (columns < image_width) & (rows >= 0) & (rows < height)
            image[rows[keep], columns[keep]] = colours[keep]
