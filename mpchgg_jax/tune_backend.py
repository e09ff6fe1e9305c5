"""The old name of :mod:`mpchgg_jax.sweeps.ray_backend` (an alias: the same module)."""
import sys

from mpchgg_jax.sweeps import ray_backend as _module

sys.modules[__name__] = _module
