"""MPC actor (SPEC §6, paper §IV-C): point-mass model, NLP, projected Gauss–Newton solver, Algorithm 2."""
from mpchgg_jax.mpc.config import CostWeights, MPCConfig
from mpchgg_jax.mpc.solver import Solution, shift_inputs, solve

__all__ = ["CostWeights", "MPCConfig", "Solution", "shift_inputs", "solve"]
