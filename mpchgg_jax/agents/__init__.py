"""The planner's learner: DDPG (networks, losses, exploration), input normaliser, HER relabelling."""
from mpchgg_jax.agents.ddpg import DDPG, DDPGState, Policy, Transition, UpdateMetrics, make_ddpg
from mpchgg_jax.agents.networks import Actor, Critic
from mpchgg_jax.agents.normaliser import NormaliserState

__all__ = ["DDPG", "DDPGState", "Policy", "Transition", "UpdateMetrics", "make_ddpg", "Actor", "Critic",
           "NormaliserState"]
