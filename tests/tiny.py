"""Tiny settings of every learner, shared by the tests that run them all."""

# Tiny settings so each run learns within one 300-step episode.
OFF_POLICY = (("warmup_steps", 64), ("batch_size", 32), ("actor_hidden", (16,)),
              ("critic_hidden", (16,)))
TINY = {
    "sac": OFF_POLICY,
    "ds-ahp-sac": OFF_POLICY + (("weight_interval", 5),),
    "sac-lag": OFF_POLICY,
    "sac-lag-single": OFF_POLICY,
    "cvpo": OFF_POLICY + (("action_samples", 4), ("next_action_samples", 2)),
    "ppo-lag": (("rollout_length", 128), ("batch_size", 32), ("epochs", 2),
                ("actor_hidden", (16,)), ("value_hidden", (16,))),
    "cpo": (("rollout_length", 128), ("batch_size", 32), ("actor_hidden", (16,)),
            ("value_hidden", (16,))),
}

# Small and fast SAC-family settings for the probe envs: few parameters, an update at every
# step and a larger tau, so a test converges in a few hundred updates.
FAST_SAC = {
    "actor_hidden": (32, 32),
    "critic_hidden": (32, 32),
    "batch_size": 32,
    "warmup_steps": 64,
    "update_every": 1,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "alpha_lr": 3e-3,
    "tau": 0.05,
}

# SAC-family settings for smoke runs on SafeNav2D: tiny networks and a short warm-up.
NAV2D_TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
}
# A fixed temperature of zero: the SAC family without its entropy terms.
NO_ENTROPY = {"autotune_alpha": False, "initial_alpha": 0.0}
