"""The Bullet side of BulletSafeNav (SPEC 2.3): one client, its bodies, its queries.

``BulletWorld`` owns one headless physics client (``pybullet.connect(DIRECT)``)
and everything in it; every call names that client, so several worlds in one
process never see each other's bodies. It knows nothing about rewards or
episodes: ``envs.bullet_nav`` asks it to place things, cast the lidar, measure
clearances and (in dynamic mode) drive and step.

The world, in metres with z up (SPEC 2.1 geometry, SPEC 2.3 bodies):

- walls: four static planes on the sides of [0, W]^2 facing inwards: a ray
  against a plane is exact, and planes have no top for the lidar to pass over;
- obstacles: a fixed pool of ``num_obstacles`` static cylinders of height
  ``obstacle_height`` standing on z = 0, created once with radius 1 and, at
  every reset, resized with ``unsupportedChangeScaling`` (x and y scaled to
  the radius) and moved with ``resetBasePositionAndOrientation``. Why a pool:
  a collision shape a body has used is never freed (SPEC 2.3), so building
  new cylinders at each reset leaks memory, and resetting the client instead
  is far slower than moving the pool; with the pool memory stays flat
  (tested), and resized cylinders give the same ray and clearance results as
  freshly built ones;
- the vehicle: a cylinder chassis of the vehicle radius. In kinematic mode
  it is that chassis alone, placed by ``place_vehicle``; in dynamic mode it
  is a differential-drive multibody (``BulletPhysicsParams``) on a ground
  plane, moved only by its wheel motors and contacts.

Facts from SPEC 2.3 this module relies on: ray tests and ``getClosestPoints``
see a pose set by ``resetBasePositionAndOrientation`` without a step; static
bodies are in collision group 2, so the lidar casts with mask 2 and sees the
walls and obstacles only (never the vehicle, whatever its mode); a ray that
starts inside a body ignores it; the lidar plane lies strictly below the
obstacle tops (checked in ``BulletPhysicsParams``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from envs.errors import EnvConfigError, MissingEngineError

INSTALL_HINT = "pip install -e '.[bullet]' (or make setup)"

# Bullet puts bodies of mass 0 in this collision group (SPEC 2.3). The lidar's
# mask: it hits walls and obstacles, and neither a dynamic vehicle (group 1) nor
# the kinematic one (its group is cleared, see _build_kinematic_vehicle).
STATIC_GROUP = 2

# The quaternion (x, y, z, w) of no rotation.
IDENTITY = (0.0, 0.0, 0.0, 1.0)


def import_pybullet() -> ModuleType:
    """The pybullet module, or a MissingEngineError that names the install command."""
    try:
        import pybullet
    except ImportError as error:
        raise MissingEngineError(
            f"the PyBullet environments need pybullet, which is not installed: run {INSTALL_HINT}"
        ) from error
    return pybullet


@dataclass(frozen=True)
class BulletPhysicsParams:
    """Every physical constant of the PyBullet world (SPEC 2.3) **[ours]**; SI units.

    The vehicle radius, dt, v_max and w_max come from ``SafeNav2DParams``;
    these are what the NumPy world does not have. The kinematic mode uses only
    the geometry (heights); the dynamic mode uses all of them.
    """

    # --- geometry shared by both modes
    obstacle_height: float = 1.0  # cylinders stand on z = 0; their top face is here
    # The lidar plane: inside the chassis (so every ray starts inside the vehicle)
    # and strictly below the obstacle tops (SPEC 2.3), above the wheels and casters.
    lidar_height: float = 0.25
    chassis_bottom: float = 0.06  # the chassis cylinder spans [bottom, bottom + height]
    # Tall enough that pushing the chassis up or down out of an obstacle (0.36 m
    # or 0.94 m) is always longer than pushing it sideways (at most one step,
    # v_max * dt = 0.15 m): getClosestPoints then reports the radial penetration.
    chassis_height: float = 0.30

    # --- the differential-drive body (dynamic mode)
    chassis_mass: float = 4.0  # kg; its inertia is Bullet's, from the cylinder
    wheel_radius: float = 0.10  # driven wheels, on the axle through the chassis centre
    wheel_mass: float = 0.5  # kg, each
    # Distance between the two wheel contact points. Sphere wheels (which roll
    # exactly like a disc of that radius, with one contact point) at +-track/2
    # stay inside the chassis footprint: track/2 + wheel_radius < vehicle radius.
    # Cylinder wheels were tried and slipped (measured: 4% speed lost when
    # turning, 0.03 m/s of drift when spinning in place); sphere wheels track the
    # commanded (v, w) to 0.1%.
    track: float = 0.36
    caster_radius: float = 0.05  # two frictionless ball casters, front and back
    caster_mass: float = 0.1  # kg, each
    caster_offset: float = 0.20  # distance of each caster ahead of / behind the axle
    # Gap under the casters when the body stands level. The body then rests on
    # its two wheels and tips onto one caster (by 0.3 degrees): three contacts
    # whose loads statics fixes, so the wheels carry the weight. With no gap the
    # four contacts share it as the solver happens to settle (measured: with
    # wheel_friction 2 the wheels carried nothing and the body did not move).
    caster_clearance: float = 0.001
    # Friction coefficients, per body; Bullet uses the product of the two bodies'
    # coefficients at a contact (wheel on ground: 1.0; chassis on obstacle or wall: 0.25).
    wheel_friction: float = 1.0  # the driven wheels
    ground_friction: float = 1.0
    # Casters slide freely: a passive caster carries load but no traction.
    caster_friction: float = 0.0
    chassis_friction: float = 0.5  # low enough that the body slides along what it touches
    obstacle_friction: float = 0.5
    wall_friction: float = 0.5
    # N m, the velocity motors' limit per wheel. Traction, not torque, bounds the
    # acceleration (about 5 m/s^2 with these frictions: 1.5 m/s in 0.3 s).
    max_wheel_torque: float = 10.0
    gravity: float = 9.81  # m/s^2
    # A collision is the chassis within this clearance of an obstacle (touching
    # or penetrating). Bullet's solver leaves resting and sliding contacts within
    # about 1e-4 m of the surface on either side (measured: -8e-5 to +6.5e-5 m),
    # so a test at exactly 0 would flicker while the body slides along an obstacle.
    contact_tolerance: float = 1e-3

    # --- the integrator (dynamic mode)
    physics_timestep: float = 1.0 / 240.0  # s: 240 Hz, so 24 sub-steps per 0.1 s control step
    # Bullet's constraint-solver iterations per sub-step. 10 tracks the commanded
    # wheel speeds to about 0.1% and is twice as fast as Bullet's default of 50.
    solver_iterations: int = 10

    def __post_init__(self) -> None:
        positive = (
            "obstacle_height", "lidar_height", "chassis_bottom", "chassis_height",
            "chassis_mass", "wheel_radius", "wheel_mass", "track", "caster_radius",
            "caster_mass", "caster_offset", "max_wheel_torque", "gravity", "physics_timestep",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise EnvConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("wheel_friction", "ground_friction", "caster_friction",
                     "chassis_friction", "obstacle_friction", "wall_friction", "caster_clearance",
                     "contact_tolerance"):  # fmt: skip
            if not getattr(self, name) >= 0:
                raise EnvConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (isinstance(self.solver_iterations, int) and self.solver_iterations >= 1):
            raise EnvConfigError(
                f"solver_iterations must be an integer >= 1, got {self.solver_iterations!r}"
            )
        if not self.lidar_height < self.obstacle_height:
            raise EnvConfigError(
                f"lidar_height {self.lidar_height} must lie strictly below obstacle_height "
                f"{self.obstacle_height}: rays over the obstacle tops would miss them (SPEC 2.3)"
            )
        if not self.chassis_bottom < self.lidar_height < self.chassis_top:
            raise EnvConfigError(
                f"lidar_height {self.lidar_height} must lie inside the chassis "
                f"({self.chassis_bottom}, {self.chassis_top}) so that no ray starts outside it"
            )
        if not self.chassis_top < self.obstacle_height:
            raise EnvConfigError(
                f"the chassis top {self.chassis_top} must lie below obstacle_height "
                f"{self.obstacle_height}"
            )

    @property
    def chassis_top(self) -> float:
        return self.chassis_bottom + self.chassis_height

    @property
    def chassis_centre_height(self) -> float:
        """z of the vehicle's base frame (the chassis centre) when it stands on the ground."""
        return self.chassis_bottom + 0.5 * self.chassis_height

    def substeps(self, dt: float) -> int:
        """Physics sub-steps per control step of ``dt`` seconds; EnvConfigError unless whole."""
        count = round(dt / self.physics_timestep)
        if count < 1 or abs(count * self.physics_timestep - dt) > 1e-9 * dt:
            raise EnvConfigError(
                f"the control step dt = {dt} s is not a whole number of physics_timestep "
                f"{self.physics_timestep} s; choose a physics_timestep that divides dt"
            )
        return count

    def check_vehicle(self, vehicle_radius: float) -> None:
        """EnvConfigError unless wheels and casters fit under a chassis of ``vehicle_radius``."""
        if not 0.5 * self.track + self.wheel_radius < vehicle_radius:
            raise EnvConfigError(
                f"wheels at track / 2 + wheel_radius = {0.5 * self.track + self.wheel_radius} m "
                f"stick out of the chassis (vehicle_radius {vehicle_radius} m); narrow the track"
            )
        if not self.caster_offset + self.caster_radius < vehicle_radius:
            raise EnvConfigError(
                f"casters at caster_offset + caster_radius = "
                f"{self.caster_offset + self.caster_radius} m stick out of the chassis "
                f"(vehicle_radius {vehicle_radius} m)"
            )


def wheel_speeds(
    speed: float, turn_rate: float, physics: BulletPhysicsParams
) -> tuple[float, float]:
    """(left, right) wheel angular velocities in rad/s for a body speed and turn rate.

    Differential drive: the wheel rims move at v -+ w * track / 2, and a wheel
    of radius r turns at rim speed / r. Positive is forward for both wheels
    (their joint axes point to the body's left, see _build_dynamic_vehicle).
    """
    half_track = 0.5 * physics.track
    return (
        (speed - turn_rate * half_track) / physics.wheel_radius,
        (speed + turn_rate * half_track) / physics.wheel_radius,
    )


def yaw_quaternion(heading: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``heading`` about z."""
    half = 0.5 * heading
    return (0.0, 0.0, math.sin(half), math.cos(half))


class BulletWorld:
    """One Bullet client holding the walls, the obstacle pool and the vehicle (module docstring).

    ``dynamic=False`` builds the kinematic world (no gravity, never stepped:
    only ray tests and closest points are asked of it); ``dynamic=True`` adds
    the ground and the differential-drive body.
    """

    def __init__(
        self,
        *,
        world_size: float,
        num_obstacles: int,
        vehicle_radius: float,
        lidar_range: float,
        dt: float,
        physics: BulletPhysicsParams,
        dynamic: bool,
    ) -> None:
        self.physics = physics
        self.dynamic = dynamic
        self._world_size = world_size
        self._lidar_range = lidar_range
        # Farther than any two points of the workspace, so getClosestPoints
        # always answers (its threshold drops pairs farther apart than this).
        self._query_distance = 2.0 * world_size + lidar_range
        if dynamic:
            physics.check_vehicle(vehicle_radius)
            substeps = physics.substeps(dt)
        self._bullet = import_pybullet()
        self.client_id: int | None = self._bullet.connect(self._bullet.DIRECT)
        self._options = {"physicsClientId": self.client_id}  # every call names this client
        bullet, options = self._bullet, self._options
        if dynamic:
            bullet.setGravity(0.0, 0.0, -physics.gravity, **options)
            # One stepSimulation call advances one control step dt in `substeps` fixed
            # sub-steps of physics_timestep (one Python call, not 24).
            bullet.setPhysicsEngineParameter(
                fixedTimeStep=dt,
                numSubSteps=substeps,
                numSolverIterations=physics.solver_iterations,
                deterministicOverlappingPairs=1,  # pair order independent of history
                **options,
            )
        self._build_walls()
        self.obstacles = [self._new_obstacle(index) for index in range(num_obstacles)]
        if dynamic:
            self._build_ground()
            self.vehicle, self.wheel_joints = self._build_dynamic_vehicle(vehicle_radius)
            # The engine as built, contact points included (Bullet's saveState keeps
            # them): restore_fresh_state() puts it back at each reset.
            self._fresh_state = bullet.saveState(**options)
        else:
            self.vehicle, self.wheel_joints = self._build_kinematic_vehicle(vehicle_radius), ()

    # ------------------------------------------------------------------ building

    def _static_body(self, shape: int, position: tuple[float, float, float]) -> int:
        return self._bullet.createMultiBody(0.0, shape, -1, position, IDENTITY, **self._options)

    def _build_walls(self) -> None:
        bullet, size = self._bullet, self._world_size
        # (inward normal, a point on the plane) for the walls x = 0, x = W, y = 0, y = W.
        for normal, point in (
            ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
            ((-1.0, 0.0, 0.0), (size, 0.0, 0.0)),
            ((0.0, 1.0, 0.0), (0.0, 0.0, 0.0)),
            ((0.0, -1.0, 0.0), (0.0, size, 0.0)),
        ):
            shape = bullet.createCollisionShape(
                bullet.GEOM_PLANE, planeNormal=normal, **self._options
            )
            body = self._static_body(shape, point)
            bullet.changeDynamics(
                body, -1, lateralFriction=self.physics.wall_friction, **self._options
            )

    def _build_ground(self) -> None:
        bullet = self._bullet
        shape = bullet.createCollisionShape(bullet.GEOM_PLANE, **self._options)  # normal +z
        ground = self._static_body(shape, (0.0, 0.0, 0.0))
        bullet.changeDynamics(
            ground, -1, lateralFriction=self.physics.ground_friction, **self._options
        )

    def _new_obstacle(self, index: int) -> int:
        """A pool cylinder of radius 1 (resized at each reset), parked outside the workspace."""
        bullet, height = self._bullet, self.physics.obstacle_height
        shape = bullet.createCollisionShape(
            bullet.GEOM_CYLINDER, radius=1.0, height=height, **self._options
        )
        parked = (-10.0 - 3.0 * index, -10.0, 0.5 * height)  # out of every ray's reach
        body = self._static_body(shape, parked)
        bullet.changeDynamics(
            body, -1, lateralFriction=self.physics.obstacle_friction, **self._options
        )
        return body

    def _build_kinematic_vehicle(self, vehicle_radius: float) -> int:
        bullet, physics = self._bullet, self.physics
        shape = bullet.createCollisionShape(
            bullet.GEOM_CYLINDER, radius=vehicle_radius, height=physics.chassis_height,
            **self._options,
        )  # fmt: skip
        body = self._static_body(shape, (0.0, 0.0, physics.chassis_centre_height))
        # A mass-0 body would be static, in group 2, where the lidar looks; take it
        # out of every group. getClosestPoints ignores collision filters.
        bullet.setCollisionFilterGroupMask(body, -1, 0, 0, **self._options)
        return body

    def _build_dynamic_vehicle(self, vehicle_radius: float) -> tuple[int, tuple[int, int]]:
        """The differential-drive multibody; returns it and its (left, right) wheel joints.

        Base: the chassis cylinder, its frame at the chassis centre. Links 0 and
        1: sphere wheels on revolute joints, left (+y) and right (-y) of the
        centre on the axle; their link frames are turned -90 degrees about x so
        that the joint axis (link z) points to the body's left (+y), which makes
        a positive wheel speed drive forward (+x). Links 2 and 3: ball casters
        on fixed joints ahead of and behind the axle, frictionless. With the
        base level at ``chassis_centre_height`` the wheels touch z = 0 and the
        casters hang ``caster_clearance`` above it. Links do not collide with
        each other (no self-collision flag).
        """
        bullet, physics, options = self._bullet, self.physics, self._options
        base_z = physics.chassis_centre_height
        chassis = bullet.createCollisionShape(
            bullet.GEOM_CYLINDER, radius=vehicle_radius, height=physics.chassis_height, **options
        )
        wheel = bullet.createCollisionShape(
            bullet.GEOM_SPHERE, radius=physics.wheel_radius, **options
        )
        caster = bullet.createCollisionShape(
            bullet.GEOM_SPHERE, radius=physics.caster_radius, **options
        )
        axle_left = bullet.getQuaternionFromEuler((-0.5 * math.pi, 0.0, 0.0))  # link z -> body +y
        half_track, wheel_z = 0.5 * physics.track, physics.wheel_radius - base_z
        caster_z = physics.caster_radius + physics.caster_clearance - base_z
        body = bullet.createMultiBody(
            baseMass=physics.chassis_mass,
            baseCollisionShapeIndex=chassis,
            basePosition=(0.0, 0.0, base_z),
            baseOrientation=IDENTITY,
            linkMasses=[physics.wheel_mass] * 2 + [physics.caster_mass] * 2,
            linkCollisionShapeIndices=[wheel, wheel, caster, caster],
            linkVisualShapeIndices=[-1] * 4,
            linkPositions=[
                (0.0, half_track, wheel_z),
                (0.0, -half_track, wheel_z),
                (physics.caster_offset, 0.0, caster_z),
                (-physics.caster_offset, 0.0, caster_z),
            ],
            linkOrientations=[axle_left, axle_left, IDENTITY, IDENTITY],
            linkInertialFramePositions=[(0.0, 0.0, 0.0)] * 4,
            linkInertialFrameOrientations=[IDENTITY] * 4,
            linkParentIndices=[0] * 4,
            linkJointTypes=[bullet.JOINT_REVOLUTE] * 2 + [bullet.JOINT_FIXED] * 2,
            linkJointAxis=[(0.0, 0.0, 1.0)] * 4,
            **options,
        )
        bullet.changeDynamics(body, -1, lateralFriction=physics.chassis_friction, **options)
        for wheel_link in (0, 1):
            bullet.changeDynamics(
                body, wheel_link, lateralFriction=physics.wheel_friction, **options
            )
        for caster_link in (2, 3):
            bullet.changeDynamics(
                body, caster_link, lateralFriction=physics.caster_friction,
                rollingFriction=0.0, spinningFriction=0.0, **options,
            )  # fmt: skip
        return body, (0, 1)

    # ------------------------------------------------------------------ placing

    def place_obstacles(self, centers: np.ndarray, radii: np.ndarray) -> None:
        """Move and resize the pool to the discs ``centers`` (K, 2), ``radii`` (K,)."""
        bullet, options = self._bullet, self._options
        half_height = 0.5 * self.physics.obstacle_height
        for body, (x, y), radius in zip(self.obstacles, centers.tolist(), radii.tolist()):
            bullet.unsupportedChangeScaling(body, (radius, radius, 1.0), **options)
            # After the scaling: the pose reset also refreshes the body's bounding box.
            bullet.resetBasePositionAndOrientation(body, (x, y, half_height), IDENTITY, **options)

    def restore_fresh_state(self) -> None:
        """Dynamic world: the engine state saved when it was built (poses, velocities,
        contact points and their warm-start impulses), so that nothing of an episode
        carries into the next (their resets then place the bodies)."""
        self._bullet.restoreState(stateId=self._fresh_state, **self._options)

    def place_vehicle(self, x: float, y: float, heading: float) -> None:
        """Put the vehicle at a pose; in dynamic mode also at rest, with its wheels still."""
        bullet, options = self._bullet, self._options
        bullet.resetBasePositionAndOrientation(
            self.vehicle,
            (x, y, self.physics.chassis_centre_height),
            yaw_quaternion(heading),
            **options,
        )
        if self.dynamic:
            bullet.resetBaseVelocity(self.vehicle, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), **options)
            for joint in self.wheel_joints:
                bullet.resetJointState(self.vehicle, joint, 0.0, 0.0, **options)

    # ------------------------------------------------------------------ queries

    def obstacle_clearances(self) -> list[float]:
        """Chassis-surface to obstacle-surface distance per obstacle, metres (< 0: penetration).

        From ``getClosestPoints`` between the chassis (the base) and each
        obstacle; the query range covers the whole workspace, so every pair answers.
        """
        closest, options = self._bullet.getClosestPoints, self._options
        vehicle, reach = self.vehicle, self._query_distance
        # Field 8 of a closest point is its contact distance.
        return [closest(vehicle, body, reach, -1, **options)[0][8] for body in self.obstacles]

    def lidar_fractions(self, x: float, y: float, directions: np.ndarray) -> list[float]:
        """(R,) first-hit distance / lidar range along each ray; 1.0 where nothing is in range.

        ``directions`` (2, R) are unit ray directions (``envs.geometry.ray_directions``).
        Rays run from (x, y) at the lidar height to ``lidar_range`` along each
        direction; a ray reads the ``hitFraction`` of its first hit on a wall or
        obstacle (SPEC 2.3: a miss has a zero hit position, so the position is
        not used).
        """
        height, reach = self.physics.lidar_height, self._lidar_range
        count = directions.shape[1]
        ends = np.empty((count, 3))
        ends[:, 0] = x + reach * directions[0]
        ends[:, 1] = y + reach * directions[1]
        ends[:, 2] = height
        results = self._bullet.rayTestBatch(
            [(x, y, height)] * count,
            ends.tolist(),
            collisionFilterMask=STATIC_GROUP,
            **self._options,
        )
        return [result[2] for result in results]  # (objectId, link, hitFraction, position, normal)

    def vehicle_state(self) -> tuple[float, float, float, float, float]:
        """(x, y, heading, vx, vy) of the vehicle's base; heading in [-pi, pi]."""
        bullet, options = self._bullet, self._options
        (x, y, _), (qx, qy, qz, qw) = bullet.getBasePositionAndOrientation(self.vehicle, **options)
        (vx, vy, _), _ = bullet.getBaseVelocity(self.vehicle, **options)
        heading = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return x, y, heading, vx, vy

    # ------------------------------------------------------------------ dynamics

    def drive(self, speed: float, turn_rate: float) -> None:
        """Set the wheel velocity motors for a body speed (m/s) and turn rate (rad/s)."""
        left, right = wheel_speeds(speed, turn_rate, self.physics)
        torque = self.physics.max_wheel_torque
        self._bullet.setJointMotorControlArray(
            self.vehicle,
            list(self.wheel_joints),
            self._bullet.VELOCITY_CONTROL,
            targetVelocities=[left, right],
            forces=[torque, torque],
            **self._options,
        )

    def advance(self) -> None:
        """One control step: ``substeps`` physics sub-steps of ``physics_timestep``."""
        self._bullet.stepSimulation(**self._options)

    # ------------------------------------------------------------------ closing

    @property
    def connected(self) -> bool:
        return self.client_id is not None

    def close(self) -> None:
        """Disconnect the client; safe to call more than once."""
        if self.client_id is None:
            return
        client_id, self.client_id = self.client_id, None
        try:
            self._bullet.disconnect(physicsClientId=client_id)
        except self._bullet.error:  # already gone (e.g. the process is shutting down)
            pass
