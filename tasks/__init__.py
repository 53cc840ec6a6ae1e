"""Task specs (SPEC 2, 3, 5): which env, its budget and how it is scored.

Importing this package registers every task with the suite's registry.
"""

from suite.registry import register_task
from tasks.bullet_nav import BULLET_NAV, BULLET_NAV_DYNAMIC, BULLET_NAV_HARD
from tasks.nav2d import NAV2D, NAV2D_HARD
from tasks.point_goal import POINT_GOAL1, POINT_GOAL1_FULL

for _task in (
    NAV2D, NAV2D_HARD, POINT_GOAL1, POINT_GOAL1_FULL,
    BULLET_NAV, BULLET_NAV_HARD, BULLET_NAV_DYNAMIC,
):  # fmt: skip
    register_task(_task)

__all__ = [
    "BULLET_NAV", "BULLET_NAV_DYNAMIC", "BULLET_NAV_HARD",
    "NAV2D", "NAV2D_HARD", "POINT_GOAL1", "POINT_GOAL1_FULL",
]  # fmt: skip
