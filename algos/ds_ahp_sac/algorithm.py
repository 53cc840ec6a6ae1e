"""DS-AHP-SAC as the suite runs it (``suite.types.SeedBatchedAlgorithm``): K seeds in lockstep,
each with its own tiered replay, safety weight and update schedule.

Progress p = member k's episodes completed / ``task.episodes`` drives

    (4.2g) curriculum         lambda_t = lam_min up to T1, linear to lam_max at T2, then lam_max
                              (:func:`algos.common.schedules.curriculum_lambda`)
    (4.2h) criteria weights   beta1(p), beta3(p) linear in p, beta2 = 1 - beta1 - beta3
    (4.2i) tier weights       W = beta1 u1 + beta2 u2 + beta3 u3 (:mod:`algos.common.tiered_replay`)
    (4.2j) importance weights optional, off by default (see there)

and each member's u2 EMAs are updated, after the learner's step, from the TD
errors of its pre-update critics.
Steps start after the warm-up and come every ``update_every`` env steps, as in
SAC.

Member k draws from ``rngs[k]`` what SAC's members draw
(:func:`~algos.common.sac_family.member_streams`): the network seed (actor,
navigation twin, safety twin built under it), the action-noise, update-noise
and replay-sampling generators; warm-up actions come from ``rngs[k]``. Per
step it draws from its sampling generator its tier counts and rows, then from
its update generator the noise of a' ~ pi(.|s'), then of a~ ~ pi(.|s); the
learner takes that noise as arguments, so finished members draw nothing.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.ahp import ahp_weights
from algos.common.lagrange import make_multiplier
from algos.common.members import LockstepMembers, Member, member_rngs, multiplier_report
from algos.common.networks import space_sizes
from algos.common.sac_family import MemberBatch, member_streams
from algos.common.schedules import curriculum_lambda
from algos.common.schedules import progress as training_progress
from algos.common.tiered_replay import NUM_TIERS, TieredReplay, importance_weights
from algos.ds_ahp_sac.config import DSAHPSACConfig
from algos.ds_ahp_sac.learner import DSAHPSACLearner
from suite.errors import SuiteError
from suite.types import TaskSpec


def make_tiered_replay(
    config: DSAHPSACConfig, obs_dim: int, act_dim: int, safety_urgency: Sequence[float]
) -> TieredReplay:
    """The four-tier replay of one member (its own tiers, r30 window, EMAs and W)."""
    return TieredReplay(
        obs_dim,
        act_dim,
        safety_urgency=safety_urgency,
        tier_capacity=config.tier_capacity,
        reward_window=config.reward_window,
        reward_percentile=config.reward_percentile,
        td_ema_rate=config.td_ema_rate,
        weight_interval=config.weight_interval,
        beta1_initial=config.beta1_initial,
        beta1_final=config.beta1_final,
        beta3_initial=config.beta3_initial,
        beta3_final=config.beta3_final,
        weighting=config.replay_weighting,
        static_criteria=config.static_criteria,
        use_importance_weights=config.importance_weights,
        importance_exponent=config.importance_exponent,
    )


# The fields of a stacked batch, in a Transition's order (as algos.common.buffers).
_FIELDS = ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated")
_TIER_INDEX = np.arange(NUM_TIERS, dtype=np.int64)

# The learner's diagnostics in the order update() reports them, after lam and the replay's.
_REPORT_ORDER = (
    "critic_loss",
    "nav_critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q_nav_mean",
    "safe_critic_loss",
    "q_safe_mean",
    "alpha_loss",
)


class DSAHPSAC(LockstepMembers):
    """K seeds of DS-AHP-SAC (SPEC 4.2, any variant) in lockstep: :class:`DSAHPSACLearner`
    plus, per member, acting, tiered replay, safety weight and the update schedule
    (:class:`LockstepMembers`).

    Member k draws its streams from ``rngs[k]`` (:func:`member_streams`), its
    warm-up actions from it, its action noise from its own generator, and
    samples its own :class:`TieredReplay` with its own stream; its progress,
    lambda_t, multiplier and update schedule are its own. A finished member keeps
    its slot, which recomputes its last batch and noise; what it produces is
    discarded (its policy was copied out at ``finish``).
    """

    Config = DSAHPSACConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: DSAHPSACConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        self.action_scale, self.obs_dim, self.act_dim = space_sizes(
            "DS-AHP-SAC", observation_space, action_space)
        rngs = member_rngs("DS-AHP-SAC", rngs)
        # All active members are due the same gradient steps and the ensemble's Adam has
        # one step count, so every member must hold a batch from the same step on.
        if config.tier_capacity < config.batch_size:
            raise SuiteError(
                f"DS-AHP-SAC needs tier_capacity >= batch_size, got tier_capacity "
                f"{config.tier_capacity} and batch_size {config.batch_size}: with smaller tiers "
                "members can hold a batch at different steps, and the ensemble's members must "
                "take their gradient steps together"
            )
        self.config = config
        self.task = task
        self.ahp = ahp_weights(config.comparison_matrix, method=config.ahp_method)  # u1, CR

        streams = [member_streams(rng) for rng in rngs]
        self.learner = DSAHPSACLearner(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=config,
            network_seeds=[stream.network_seed for stream in streams],
        )
        self.member_states = [
            Member(
                rng,
                stream,
                make_tiered_replay(config, self.obs_dim, self.act_dim, self.ahp.weights),
                self._new_multiplier(),
            )
            for rng, stream in zip(rngs, streams)
        ]

        # One stacked mini-batch, noise and importance weights, reused every step:
        # member k's rows are written into slot k (the numpy views share the memory),
        # cheaper than sampling and stacking (docs/benchmarks.md).
        members, batch = len(rngs), config.batch_size
        shapes = {
            "obs": (members, batch, self.obs_dim),
            "action": (members, batch, self.act_dim),
            "next_obs": (members, batch, self.obs_dim),
        }
        self._batch_tensors = {
            name: torch.zeros(shapes.get(name, (members, batch))) for name in _FIELDS
        }
        # The fields the learner reads: ``truncated`` is not (a truncated step
        # bootstraps like any other), so it is not gathered and stays 0.
        self._batch_arrays = {
            name: tensor.numpy()
            for name, tensor in self._batch_tensors.items()
            if name != "truncated"
        }
        self.batch = MemberBatch(**self._batch_tensors)
        self.next_noise = torch.zeros(members, batch, self.act_dim)  # (K, B, act_dim)
        self.noise = torch.zeros(members, batch, self.act_dim)  # (K, B, act_dim)
        self.batch_weights = torch.ones(members, batch) if config.importance_weights else None

    def _new_multiplier(self) -> Any:
        return make_multiplier(self.config, self.task) if self.config.has_multiplier else None

    # -- schedules -------------------------------------------------------------------

    def progress(self, member: int) -> float:
        """Member ``member``'s p = episodes completed / the task's episode budget, in [0, 1]."""
        return training_progress(self.member_states[member].episodes_done, self.task.episodes)

    def curriculum_lam(self, p: float) -> float:
        """(4.2g) lambda_t at progress ``p``."""
        config = self.config
        return curriculum_lambda(
            p,
            lam_min=config.lam_min,
            lam_max=config.lam_max,
            ramp_start=config.lam_ramp_start,
            ramp_end=config.lam_ramp_end,
        )

    def lam(self, member: int) -> float:
        """Member ``member``'s safety weight: lambda_t (4.2g); its multiplier in no-ds; the
        larger of the two in the budget variant."""
        multiplier = self.member_states[member].multiplier
        if multiplier is not None and not self.config.dual_stream:
            return multiplier.value
        curriculum = self.curriculum_lam(self.progress(member))
        return curriculum if multiplier is None else max(curriculum, multiplier.value)

    # -- learning ----------------------------------------------------------------

    def _draw(self, member: int) -> np.ndarray:
        """Member ``member``'s tiered mini-batch into its slot of the stacked batch, with its
        importance weights, then its update noise (a' first, then a~); its tier counts (4,)."""
        state = self.member_states[member]
        batch_size = self.config.batch_size
        replay = state.replay
        counts, indices = replay.draw_indices(
            batch_size, state.streams.sample_rng, progress=self.progress(member)
        )
        replay.gather_into(
            counts, indices, {name: array[member] for name, array in self._batch_arrays.items()}
        )
        if self.batch_weights is not None:
            tiers = np.repeat(_TIER_INDEX, counts)  # (B,)
            self.batch_weights.numpy()[member] = importance_weights(
                tiers, replay.weights, replay.sizes, replay.importance_exponent
            )
        generator = state.streams.update_generator
        torch.randn((batch_size, self.act_dim), generator=generator, out=self.next_noise[member])
        torch.randn((batch_size, self.act_dim), generator=generator, out=self.noise[member])
        return counts

    def gradient_step(self, members: list[int]) -> dict[int, dict[str, float]]:
        """One step for every member: those in ``members`` draw and report; the others'
        slots recompute their last batch and noise, and that is discarded."""
        lams = [self.lam(k) for k in range(self.members)]
        counts = {k: self._draw(k) for k in members}
        diagnostics, td_error = self.learner.gradient_step(
            self.batch,
            lam=torch.tensor(lams, dtype=torch.float32),
            next_noise=self.next_noise,
            noise=self.noise,
            weights=self.batch_weights,
        )
        td_errors = td_error.numpy()  # (K, B)
        for k in members:
            self.member_states[k].replay.update_td_errors_by_counts(counts[k], td_errors[k])
        names = list(diagnostics)
        values = torch.stack([diagnostics[name] for name in names]).tolist()  # (keys, K)
        reports = {}
        for k in members:
            state = self.member_states[k]
            state.gradient_updates += 1
            report = {"lam": float(lams[k]), **state.replay.diagnostics()}
            if state.multiplier is not None:
                multiplier = multiplier_report(state.multiplier)
                report["multiplier"] = multiplier["lam"]
                report["lam_at_clip"] = multiplier["lam_at_clip"]
            for name in _REPORT_ORDER:
                if name in diagnostics:
                    report[name] = values[names.index(name)][k]
            reports[k] = report
        return reports

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it): the ensembles and their optimisers, and
        per member its replay, counters, streams, multiplier and final actor;
        also the stacked batch and noise, which finished members' slots reuse.
        """
        return copy.deepcopy(
            {
                "members": self.members_state(),
                **self.learner.networks_state(),
                "batch": dict(self._batch_tensors),
                "next_noise": self.next_noise,
                "noise": self.noise,
                "weights": self.batch_weights,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and member count)."""
        self.load_members_state(state["members"])
        self.learner.load_networks_state(state)
        with torch.no_grad():
            for name, tensor in self._batch_tensors.items():
                tensor.copy_(state["batch"][name])
            self.next_noise.copy_(state["next_noise"])
            self.noise.copy_(state["noise"])
            if self.batch_weights is not None:
                self.batch_weights.copy_(state["weights"])
