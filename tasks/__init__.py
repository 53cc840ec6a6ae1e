"""Task specs (SPEC 2, 3, 5): which env, its budget and how it is scored; and the protocols.

Importing this package registers every task and protocol with the suite's registry.
"""

from suite.registry import register_protocol, register_task
from tasks.bullet_nav import BULLET_NAV, BULLET_NAV_DYNAMIC, BULLET_NAV_HARD
from tasks.nav2d import NAV2D, NAV2D_HARD
from tasks.point_goal import POINT_GOAL1, POINT_GOAL1_FULL
from tasks.protocols import PROTOCOLS

for _task in (
    NAV2D, NAV2D_HARD, POINT_GOAL1, POINT_GOAL1_FULL,
    BULLET_NAV, BULLET_NAV_HARD, BULLET_NAV_DYNAMIC,
):  # fmt: skip
    register_task(_task)
for _protocol in PROTOCOLS:
    register_protocol(_protocol)

__all__ = [
    "BULLET_NAV", "BULLET_NAV_DYNAMIC", "BULLET_NAV_HARD",
    "NAV2D", "NAV2D_HARD", "POINT_GOAL1", "POINT_GOAL1_FULL",
]  # fmt: skip
