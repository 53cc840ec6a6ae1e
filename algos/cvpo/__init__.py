"""Constrained Variational Policy Optimization (CVPO), SPEC 4.6: K seeds at once (one seed is K = 1).

Liu, Cen, Isenbaev, Liu, Wu, Li and Zhao (2022), "Constrained Variational
Policy Optimization for Safe Reinforcement Learning": safe RL as inference,
solved by expectation-maximisation in the style of MPO (Abdolmaleki et al.
2018, "Maximum a Posteriori Policy Optimisation"). Off-policy, with a twin
reward critic Q_r, a twin cost critic Q_c, their target copies and a target
policy pi_old (a polyak copy of the actor pi_theta). The labels (4.6a)-(4.6k)
are ours, under SPEC section 4.6; each module states the equations it
implements, read in this order:

- :mod:`algos.cvpo.config`: the settings, and the E-step's cost limit
  q_c_limit from the task's budget;
- :mod:`algos.cvpo.critics`: policy evaluation, (4.6a-c), and the target
  critics' pass;
- :mod:`algos.cvpo.e_step`: the constrained E-step in its convex dual, (4.6d-f);
- :mod:`algos.cvpo.entry_major`: the small per-state matrices the M-step works on;
- :mod:`algos.cvpo.m_step`: weighted maximum likelihood under decoupled trust
  regions, (4.6g-j);
- :mod:`algos.cvpo.policy`: the Cholesky-Gaussian actor, clipped to the box;
- :mod:`algos.cvpo.learner`: one update of K members, (4.6a-k);
- :mod:`algos.cvpo.algorithm`: acting, replay and the update schedule per member.

Departures from the original code (liuzuxin/cvpo-safe-rl), each [ours]:
- (4.6g) is a weighted sum over the S samples (the MPO objective); the
  original averages over them, which scales J by 1/S against the KL terms,
  so its alpha step sizes and caps are, in our units, S times its numbers;
- the cost critic is a twin (the original: one network) and, like the
  reward critic, bootstraps through truncation but not termination (the
  original's cost critic bootstraps through both); the next-state values
  are expectations over S' samples from pi_old (the original uses one
  sample from pi_theta);
- no gradient-norm clip on the actor (the original clips at 0.01, which
  Adam's per-parameter normalisation mostly undoes).
"""

from algos.cvpo.algorithm import CVPO
from algos.cvpo.config import CVPOConfig
from algos.cvpo.learner import CVPOLearner
from algos.cvpo.policy import CholeskyGaussianActor

__all__ = ["CVPO", "CVPOConfig", "CVPOLearner", "CholeskyGaussianActor"]
