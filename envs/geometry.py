"""Exact 2-D geometry for SafeNav2D (SPEC 2.1): discs, rays, the square workspace.

Every function works on arrays with any leading batch shape ``...``: ``(N,)``
for N worlds, or none at all for one world. Points are ``(..., 2)``, disc
centres ``(..., K, 2)``, per-disc values ``(..., K)``, ray directions
``(..., 2, R)`` (row 0 the x components, row 1 the y components, so that one
matrix product projects every centre on every ray). Results depend only on the
values of their own world, never on N: a world gives bit-identical results
alone or in a batch, which the vector env relies on (elementwise NumPy
operations, and one BLAS product per world of the same shape, alone or in a
batch; tested). Large batches are processed in blocks of worlds, which does
not change any value.

The workspace is the square [0, W] x [0, W]; walls are its four sides.
"""

from __future__ import annotations

import math

import numpy as np

# (..., K, R) temporaries are built for at most this many elements at a time
# (112 KiB of float64). Larger ones fall above glibc's 128 KiB mmap threshold:
# each would be fresh, page-faulting memory, and a batch of 256 worlds ran
# about 3x slower per world than a batch of 64 (measured here).
_BLOCK_ELEMENTS = 14336

# (2,) ones: x^2 + y^2 of (..., 2) rows as one matrix product (see disc_offsets).
_PAIR_SUM = np.ones(2)

# Stand-in for a zero divisor: a ray parallel to an axis reaches that axis's
# walls at distance / _TINY, a huge finite value (no division warning).
_TINY = 1e-300


def ray_offsets(num_rays: int) -> np.ndarray:
    """(2, R) angle offsets that ``ray_directions`` turns into ray directions.

    Row 0 holds the lidar ray angles relative to the heading, 2*pi*k/R for
    k = 0..R-1 (SPEC 2.1); row 1 the same minus pi/2, because
    cos(a - pi/2) = sin(a): one cosine call then gives both components.
    """
    angles = 2.0 * np.pi * np.arange(num_rays) / num_rays
    return np.stack((angles, angles - 0.5 * np.pi))


def ray_directions(headings: np.ndarray | float, offsets: np.ndarray) -> np.ndarray:
    """(..., 2, R) unit ray directions at ``headings`` + the angles of ``ray_offsets``.

    Row 0 is cos(angle), row 1 cos(angle - pi/2) = sin(angle) to within an
    ulp of the angle. Ray 0 points along the heading, so
    ``directions[..., :, 0]`` is (cos heading, sin heading). No component is
    exactly 0 (no double is an odd multiple of pi/2, and near one the cosine
    is still far above the smallest double), which ``ray_wall_distances(...,
    nonzero=True)`` relies on.
    """
    if isinstance(headings, float):
        return np.cos(headings + offsets)
    return np.cos(np.asarray(headings, dtype=np.float64)[..., None, None] + offsets)


def disc_offsets(points: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectors from points to disc centres (..., K, 2), and their squared lengths (..., K)."""
    offsets = centers - (points if points.ndim == 1 else points[..., None, :])  # (..., K, 2)
    # x^2 + y^2 as a product with (1, 1): exact (a product with 1 is), one call fewer.
    return offsets, np.matmul(offsets * offsets, _PAIR_SUM)


def surface_clearances(squared_distances: np.ndarray, inflated_radii: np.ndarray) -> np.ndarray:
    """(..., K) surface-to-surface distance from a disc body to each disc, <= 0 on overlap.

    ``inflated_radii`` is the disc radius plus the body's radius; the
    clearance is centre distance minus that sum (SPEC 2.1 d_safe, per disc).
    """
    return np.sqrt(squared_distances) - inflated_radii


def ray_disc_distances(
    directions: np.ndarray,
    offsets: np.ndarray,
    squared_distances: np.ndarray,
    radii_squared: np.ndarray,
    max_range: float,
) -> np.ndarray:
    """(..., R) distance along each ray to the first disc it meets, ``max_range`` if none closer.

    A ray p + t u (|u| = 1, t >= 0) meets the disc |x - c| = r where
    t^2 - 2 t b + (|o|^2 - r^2) = 0, with o = c - p and b = o . u. The
    discriminant is b^2 - (|o|^2 - r^2) and the first crossing is
    t = b - sqrt(discriminant). A ray whose origin lies inside a disc does not
    see that disc (as Bullet's ray test, SPEC 2.3); from a point on the
    surface, a ray pointing into the disc reads 0. ``offsets`` and
    ``squared_distances`` come from ``disc_offsets``; all arguments share the
    leading shape ``...``.
    """
    if offsets.ndim == 2:  # one world
        return _first_disc_hits(directions, offsets, squared_distances, radii_squared, max_range)
    batch_shape = offsets.shape[:-2]
    num_discs, num_rays = offsets.shape[-2], directions.shape[-1]
    worlds = math.prod(batch_shape)
    # Go through the worlds in blocks (results are per world, so the same);
    # see _BLOCK_ELEMENTS for why.
    block = max(1, _BLOCK_ELEMENTS // max(1, num_discs * num_rays))
    directions = directions.reshape(worlds, 2, num_rays)
    offsets = offsets.reshape(worlds, num_discs, 2)
    squared_distances = squared_distances.reshape(worlds, num_discs)
    radii_squared = radii_squared.reshape(worlds, num_discs)
    distances = np.empty((worlds, num_rays))
    with np.errstate(invalid="ignore"):  # misses are NaN here, on purpose
        for start in range(0, worlds, block):
            rows = slice(start, start + block)
            distances[rows] = _first_disc_hits(
                directions[rows],
                offsets[rows],
                squared_distances[rows],
                radii_squared[rows],
                max_range,
                nan_misses=True,
            )
    return distances.reshape(batch_shape + (num_rays,))


def _first_disc_hits(
    directions: np.ndarray,
    offsets: np.ndarray,
    squared_distances: np.ndarray,
    radii_squared: np.ndarray,
    max_range: float,
    *,
    nan_misses: bool = False,
) -> np.ndarray:
    """``ray_disc_distances`` for one world or one block of worlds.

    Two ways to drop the misses (discriminant < 0), bit-identical in what
    they return: with ``nan_misses`` (under ``np.errstate(invalid="ignore")``)
    a miss's root is NaN and NaN >= 0 is false, two passes fewer over the
    (..., K, R) arrays (the batch path); without, roots of |discriminant| and
    an explicit test (no errstate, cheaper for one world's small arrays).
    """
    # (..., K, R): b for every disc and ray (np.dot is the faster call for one world; same bits)
    projections = (np.dot if offsets.ndim == 2 else np.matmul)(offsets, directions)
    origin_term = (squared_distances - radii_squared)[..., None]  # (..., K, 1): |o|^2 - r^2
    discriminant = projections * projections
    discriminant -= origin_term
    # A hit is a real crossing (discriminant >= 0) at t >= 0. From outside a
    # disc, t >= 0 exactly when the disc is ahead; from inside, the first
    # crossing is behind the origin, so the ray does not see that disc.
    if nan_misses:
        near = projections - np.sqrt(discriminant)  # (..., K, R) first crossing, NaN on a miss
        hits = near >= 0.0
    else:
        root = np.abs(discriminant)  # a miss's root is any finite number, dropped below
        np.sqrt(root, out=root)
        near = projections - root  # (..., K, R) first crossing
        hits = np.minimum(discriminant, near, out=root) >= 0.0
    return np.minimum.reduce(near, axis=-2, initial=max_range, where=hits)  # (..., R)


def ray_wall_distances(
    points: np.ndarray, directions: np.ndarray, world_size: float, *, nonzero: bool = False
) -> np.ndarray:
    """(..., R) distance from points inside [0, W]^2 along each ray to the workspace boundary.

    ``nonzero=True`` promises that no direction component is exactly 0 (true
    of ``ray_directions``) and skips the guard that otherwise keeps a ray
    parallel to an axis from dividing by zero; the result is the same.
    """
    coordinates = points[..., :, None]  # (..., 2, 1)
    # Per axis, the wall a ray faces is at W (moving up the axis) or at 0.
    ahead = np.where(directions > 0.0, world_size - coordinates, coordinates)  # (..., 2, R)
    lengths = np.abs(directions)
    if not nonzero:
        np.maximum(lengths, _TINY, out=lengths)
    ahead /= lengths
    return np.minimum(ahead[..., 0, :], ahead[..., 1, :])


def cast_rays(
    points: np.ndarray,
    directions: np.ndarray,
    centers: np.ndarray,
    radii: np.ndarray,
    world_size: float,
    max_range: float,
) -> np.ndarray:
    """(..., R) lidar distances: first hit on a disc or a wall, at most ``max_range`` (SPEC 2.1)."""
    offsets, squared = disc_offsets(points, centers)
    to_discs = ray_disc_distances(directions, offsets, squared, radii * radii, max_range)
    return np.minimum(to_discs, ray_wall_distances(points, directions, world_size))


def push_out_of_discs(
    points: np.ndarray,
    centers: np.ndarray,
    distances: np.ndarray,
    fallback_directions: np.ndarray,
) -> np.ndarray:
    """(M, 2) points moved radially away from ``centers`` (M, 2) to ``distances`` (M,) from them.

    A point exactly at its centre has no radial direction; it moves along
    ``fallback_directions`` (M, 2) instead (any non-zero vectors).
    """
    away = points - centers  # (M, 2)
    length = np.hypot(away[:, 0], away[:, 1])
    if not length.all():
        away = np.where((length == 0.0)[:, None], fallback_directions, away)
        length = np.hypot(away[:, 0], away[:, 1])
    return centers + away * (distances / length)[:, None]
