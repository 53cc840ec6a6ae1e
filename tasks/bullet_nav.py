"""The PyBullet twins of the SafeNav2D tasks (SPEC 2.3) with nav2d's budget (SPEC 4, 5).

``bullet-nav`` and ``bullet-nav-hard`` use the kinematic vehicle (SafeNav2D's
motion, Bullet's lidar and clearance); ``bullet-nav-dynamic`` drives the
differential-drive body through wheel motors on the 15 m world. The ``bullet``
protocol (SPEC 5) runs ``bullet-nav``.
"""

from dataclasses import replace

from tasks.nav2d import NAV2D, NAV2D_HARD

# The NumPy tasks' budget, windows and seeds, so the two worlds are scored alike.
BULLET_NAV = replace(
    NAV2D,
    id="bullet-nav",
    env_id="BulletSafeNav-v0",
    description="SafeNav2D in PyBullet, kinematic vehicle: 15 m world, 10 cylinders, fixed goal",
)

BULLET_NAV_HARD = replace(
    NAV2D_HARD,
    id="bullet-nav-hard",
    env_id="BulletSafeNavHard-v0",
    description="SafeNav2D-Hard in PyBullet, kinematic vehicle: 20 m world, 20 cylinders, "
    "random goal",
)

BULLET_NAV_DYNAMIC = replace(
    NAV2D,
    id="bullet-nav-dynamic",
    env_id="BulletSafeNavDynamic-v0",
    description="SafeNav2D in PyBullet, differential-drive body on wheel motors: 15 m world, "
    "10 cylinders, fixed goal",
)
