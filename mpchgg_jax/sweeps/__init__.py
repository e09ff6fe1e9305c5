"""Sweeps: learner settings × seeds vmapped in one program (learner, runner), MPC and actor
settings over one planner (evaluation, eval_runner), and the Ray Tune backend."""
