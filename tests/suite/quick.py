"""A quick SafeNav2D task for the tests that keep and replay policies: episodes of at most
100 steps and 2 held-out episodes (the study's task has 300 and 20). Named by reference,
``--task tests.suite.quick:NAV2D_QUICK``, as any TaskSpec of one's own."""

from dataclasses import replace

from tasks.nav2d import NAV2D

NAV2D_QUICK = replace(NAV2D, id="nav2d-quick", max_episode_steps=100, eval_episodes=2)
TASK = "tests.suite.quick:NAV2D_QUICK"
