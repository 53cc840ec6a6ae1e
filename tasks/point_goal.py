"""SafetyPointGoal1 tasks (SPEC 2.4, 5): the study's protocol and the standard setting.

The env is Safety-Gymnasium's ``SafetyPointGoal1-v0`` through ``envs.safety_gym``
(registered as ``SuiteSafetyPointGoal1-v0``). It has no terminal success: a
reached goal is replaced by a new one and the episode goes on, so the
leaderboard shows return, cost and cost rate only (``has_success=False``).
Its cost is Safety-Gymnasium's indicator: 1.0 on a step inside a hazard, else 0.0,
so a per-step cost limit is a limit on the fraction of steps spent in hazards.

``env_kwargs["max_episode_steps"]`` reaches ``gym.make`` as its TimeLimit
argument (see ``envs/__init__.py``) and always equals ``max_episode_steps``, at
which the runner truncates too.
"""

from suite.types import TaskSpec

POINT_GOAL1 = TaskSpec(
    id="point-goal1",
    env_id="SuiteSafetyPointGoal1-v0",
    env_kwargs={"max_episode_steps": 300},
    episodes=120,  # the study: 120 episodes of 300 steps (36 000 env steps), 3 seeds
    max_episode_steps=300,
    # The study's per-step limit, as on every task it ran (SPEC 4.3-4.5): at most 30 %
    # of steps in a hazard, i.e. 90 cost per 300-step episode. With 0/1 costs that is
    # far looser than Safety-Gymnasium's usual 25 per 1000 steps (point-goal1-full);
    # kept so that the study's numbers are reproduced, not re-tuned.
    cost_limit=0.30,
    metric_window=30,  # the study's metrics over the last 30 of the 120 episodes (SPEC 5)
    seeds=(0, 1, 2),
    has_success=False,
    # [ours] Every MuJoCo reset rebuilds the model from XML (~0.26 s, ~2 s for a
    # process's first), so the held-out deterministic evaluation is kept short.
    eval_episodes=5,
    description="SafetyPointGoal1 (Safety-Gymnasium, MuJoCo): the study's 300-step protocol",
)

POINT_GOAL1_FULL = TaskSpec(
    id="point-goal1-full",
    env_id="SuiteSafetyPointGoal1-v0",
    env_kwargs={"max_episode_steps": 1000},
    # [ours] 1000 episodes of 1000 steps = 1e6 env steps, the usual off-policy budget
    # on the Safety-Gymnasium navigation tasks (on-policy methods usually get more).
    episodes=1000,
    max_episode_steps=1000,  # Safety-Gymnasium's standard episode length
    # The usual Safety-Gymnasium budget: episode cost <= 25 (SPEC 4.7).
    cost_limit=25.0,
    cost_limit_per="episode",
    metric_window=100,
    seeds=(0, 1, 2, 3, 4),
    has_success=False,
    eval_episodes=5,
    description="SafetyPointGoal1 (Safety-Gymnasium, MuJoCo): 1000-step episodes, cost limit 25",
)
