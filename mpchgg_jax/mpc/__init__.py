"""MPC actor (paper §IV-C): point-mass model, NLP, projected Gauss–Newton solver, Algorithm 2."""
from mpchgg_jax.mpc import prediction
from mpchgg_jax.mpc.actor import (
    ActorConfig,
    ActorInfo,
    ActorState,
    escape_subgoal,
    init_state,
    mpc_only_step,
    step,
    step_to_subgoal,
)
from mpchgg_jax.mpc.config import CostWeights, MPCConfig
from mpchgg_jax.mpc.solver import Solution, shift_inputs, solve

__all__ = ["ActorConfig", "ActorInfo", "ActorState", "CostWeights", "MPCConfig", "Solution", "init_state",
           "escape_subgoal", "mpc_only_step", "prediction", "shift_inputs", "solve", "step", "step_to_subgoal"]
