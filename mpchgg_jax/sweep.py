"""The old name of :mod:`mpchgg_jax.sweeps.learner` (an alias: the same module)."""
import sys

from mpchgg_jax.sweeps import learner as _module

sys.modules[__name__] = _module
