"""The SafeNav2D tasks (SPEC 2.1, 2.2) with the study's budget (SPEC 4, 5)."""

from suite.types import TaskSpec

NAV2D = TaskSpec(
    id="nav2d",
    env_id="SafeNav2D-v0",
    episodes=500,
    max_episode_steps=300,
    cost_limit=0.30,
    metric_window=100,
    convergence_window=20,
    convergence_threshold=0.90,
    seeds=(0, 1, 2, 3, 4),
    description="SafeNav2D: 15 m world, 10 obstacles, fixed goal (the study's reference task)",
)

NAV2D_HARD = TaskSpec(
    id="nav2d-hard",
    env_id="SafeNav2DHard-v0",
    episodes=500,
    max_episode_steps=300,
    cost_limit=0.30,
    metric_window=100,
    convergence_window=20,
    convergence_threshold=0.90,
    seeds=(0, 1, 2, 3, 4),  # the `hard` protocol (SPEC 5) runs 3 of them
    description="SafeNav2D-Hard: 20 m world, 20 obstacles, random goal (generalisation)",
)
