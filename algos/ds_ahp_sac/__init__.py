"""DS-AHP-SAC, SPEC 4.2 (the study's method): K seeds at once (one seed is K = 1).

"An improved safe soft actor-critic path planning algorithm ... based on a
dual-stream Q-network and dynamic AHP": SAC (SPEC 4.1) with a navigation
stream and a safety stream of twin critics, a curriculum weight lambda_t on
the safety term of the actor loss, and a replay of four tiers sampled by
dynamic AHP weights. The labels (4.2a)-(4.2j) are ours, under SPEC section
4.2. Every member k = 1..K has its own tiered mini-batch, temperature alpha_k,
safety weight lam_k and noise streams; the optimised objective is the sum over
members. Each module states the equations it implements:

- :mod:`algos.ds_ahp_sac.losses`: both streams' targets and losses and the
  actor loss, (4.2a-d), and the no-ds single stream;
- :mod:`algos.ds_ahp_sac.config`: the settings;
- :mod:`algos.ds_ahp_sac.learner`: one gradient step of K members, (4.2a-f);
- :mod:`algos.ds_ahp_sac.algorithm`: per member, acting, the tiered replay and
  its AHP weights, the curriculum and the safety weight, (4.2g-j).

The ``no-ds`` ablation (``critic="single-stream-lagrangian"``) keeps the
tiered AHP replay and replaces the two streams by the critic of SPEC 4.3's
``sac-lag-single``: one twin Q on the penalised reward r - lam c, lam a
Lagrange multiplier on the task's budget.

**[ours]** The ``budget`` variant (``safety_weight="budget"``, SPEC 4.7) keeps
both streams and puts the study's method under the task's budget: its safety
weight is max(lambda_t, lam), lam a Lagrange multiplier of the same settings
on each finished episode's cost against d, so the curriculum stays its floor
and the multiplier raises the weight while the budget is exceeded. The
default (``"curriculum"``) is the study's fixed-penalty method, whose
trade-off curve is its lambda_max sweep.
"""

from algos.ds_ahp_sac.algorithm import DSAHPSAC
from algos.ds_ahp_sac.config import SPEC_COMPARISON_MATRIX, DSAHPSACConfig
from algos.ds_ahp_sac.learner import DSAHPSACLearner

__all__ = ["DSAHPSAC", "SPEC_COMPARISON_MATRIX", "DSAHPSACConfig", "DSAHPSACLearner"]
