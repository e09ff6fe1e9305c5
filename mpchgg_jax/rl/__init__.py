"""The planner's learner: DDPG (networks, losses, exploration), input normaliser, HER relabelling."""
from mpchgg_jax.rl.ddpg import DDPG, DDPGState, Policy, Transition, UpdateMetrics, make_ddpg
from mpchgg_jax.rl.networks import Actor, Critic
from mpchgg_jax.rl.normaliser import NormaliserState

__all__ = ["DDPG", "DDPGState", "Policy", "Transition", "UpdateMetrics", "make_ddpg", "Actor", "Critic",
           "NormaliserState"]
