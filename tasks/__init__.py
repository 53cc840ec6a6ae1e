"""Task specs (SPEC 2, 3, 5): which env, its budget and how it is scored.

Importing this package registers every task with the suite's registry.
"""

from suite.registry import register_task
from tasks.nav2d import NAV2D, NAV2D_HARD

for _task in (NAV2D, NAV2D_HARD):
    register_task(_task)

__all__ = ["NAV2D", "NAV2D_HARD"]
