"""What the on-policy methods share (PPO-Lagrangian, SPEC 4.4; CPO, SPEC 4.5).

Both learn a Gaussian policy with a reward and a cost value network from rollouts
that a :class:`~algos.common.rollout_buffer.RolloutCollector` gathers, fan their
random streams out of the run's generator in the same order, fit each value network
with one flat Adam optimiser, and checkpoint all of it. They differ in how the policy
moves (a clipped surrogate and Adam; CPO's trust-region step) and in what they add to
the state (PPO-Lag: the policy's optimiser and the multiplier), which a subclass
names in :attr:`OnPolicyActorCritic.state_parts`.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from algos.common.flat import FlatParameters, flat_adam
from algos.common.networks import space_sizes
from algos.common.policies import GaussianPolicy, ValueNetwork
from algos.common.rollout_buffer import RolloutCollector
from algos.common.seeding import (
    derive_seed,
    numpy_rng_state,
    set_numpy_rng_state,
    torch_generator,
    torch_seeded,
)
from suite.types import EpisodeRecord, TaskSpec, Transition


class OnPolicyActorCritic:
    """The policy, the two value networks and their optimisers, the collector, the
    counters and the random streams; ``act``, ``observe`` and the checkpoint methods of
    the Algorithm protocol. A subclass sets :attr:`display_name`, adds what else it
    checkpoints to :attr:`state_parts` and, where its policy needs second derivatives,
    sets :attr:`twice_differentiable_policy`.

    ``config`` needs ``actor_hidden``, ``value_hidden``, ``activation``,
    ``log_std_init``, ``value_lr`` and ``rollout_length``.
    """

    display_name: ClassVar[str] = "an on-policy method"
    twice_differentiable_policy: ClassVar[bool] = False
    # The attributes a checkpoint holds (each with state_dict and load_state_dict), in
    # the order its checksum (suite.resolved.state_checksum) reads them.
    state_parts: ClassVar[tuple[str, ...]] = (
        "policy", "value_reward", "value_cost", "value_reward_optimizer",
        "value_cost_optimizer", "collector",
    )

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: Any,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.task = task
        self.action_scale, self.obs_dim, self.act_dim = space_sizes(
            self.display_name, observation_space, action_space)

        # Every random stream fans out from ``rng``, drawn here once and in this order
        # (a run's numbers depend on it): network initialisation, action noise,
        # mini-batch shuffling.
        self._rng = rng
        network_seed = derive_seed(rng)
        act_generator = torch_generator(derive_seed(rng))
        self._minibatch_rng = np.random.default_rng(derive_seed(rng))

        with torch_seeded(network_seed):
            self.policy = GaussianPolicy(
                self.obs_dim,
                self.act_dim,
                config.actor_hidden,
                config.activation,
                config.log_std_init,
                twice_differentiable=self.twice_differentiable_policy,
            )
            self.value_reward = ValueNetwork(self.obs_dim, config.value_hidden, config.activation)
            self.value_cost = ValueNetwork(self.obs_dim, config.value_hidden, config.activation)
        # Each value network one flat buffer (algos.common.flat): one fused Adam call, one
        # zeroing and one gradient norm per step.
        self._value_reward_flat = FlatParameters(self.value_reward.parameters())
        self._value_cost_flat = FlatParameters(self.value_cost.parameters())
        self.value_reward_optimizer = flat_adam((self._value_reward_flat, config.value_lr))
        self.value_cost_optimizer = flat_adam((self._value_cost_flat, config.value_lr))
        self.collector = RolloutCollector(
            policy=self.policy,
            value_reward=self.value_reward,
            value_cost=self.value_cost,
            action_scale=self.action_scale,
            obs_dim=self.obs_dim,
            rollout_length=config.rollout_length,
            generator=act_generator,
        )
        self.env_steps = 0
        self.episodes_done = 0
        self.updates = 0  # rollouts learned from

    # -- the Algorithm protocol ------------------------------------------------

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        """The clipped mean if ``deterministic``, else a clipped sample of pi(.|s)."""
        return self.collector.act(obs, deterministic=deterministic)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        self.collector.observe(transition, finished_episodes)
        self.env_steps += 1
        self.episodes_done += len(finished_episodes)

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically, as a deep copy
        (tensors, plain containers and numbers: survives ``torch.load(weights_only=True)``)."""
        state = {name: getattr(self, name).state_dict() for name in self.state_parts}
        state["counters"] = {
            "env_steps": self.env_steps,
            "episodes_done": self.episodes_done,
            "updates": self.updates,
        }
        state["rng"] = numpy_rng_state(self._rng)
        state["minibatch_rng"] = numpy_rng_state(self._minibatch_rng)
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces and config)."""
        for name in self.state_parts:
            getattr(self, name).load_state_dict(state[name])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes_done = int(counters["episodes_done"])
        self.updates = int(counters["updates"])
        set_numpy_rng_state(self._rng, state["rng"])
        set_numpy_rng_state(self._minibatch_rng, state["minibatch_rng"])

    def policy_state(self) -> dict[str, Any]:
        """suite.types.PolicyState: the Gaussian policy (its mean network and log-std),
        all that acting needs; no value network, optimiser, rollout or stream."""
        return {"policy": copy.deepcopy(self.policy.state_dict())}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        """The saved policy in place (the collector acts through the same module)."""
        self.policy.load_state_dict(state["policy"])
