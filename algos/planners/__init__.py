"""Classical planners for the SafeNav2D family: non-learning rows beside the learners (issue 16).

- ``apf`` (:mod:`algos.planners.apf`): an artificial potential field on the 23-float
  observation only (goal bearing, lidar);
- ``dwa`` (:mod:`algos.planners.dwa`): the dynamic window approach on the same
  observation (sampled (v, w) arcs scored on heading, clearance and speed);
- ``reference-planner`` (:mod:`algos.planners.reference`): privileged, it reads each
  episode's layout through the rollout's reset hook (``suite.types.ResetObserver``)
  and tracks the minimum-cost path of the task's own cost with pure pursuit: the
  suite's estimate of the least cost this world and vehicle allow.

All three implement ``suite.types.Algorithm``, are registered with ``learns=False``,
draw no randomness (their actions are a function of the observation, and for the
reference planner of the layout) and read the vehicle's limits, lidar and cost
constants from the task's env registration (:func:`algos.planners.common.world_params`),
never from the env object.
"""
