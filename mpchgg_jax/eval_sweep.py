"""The old name of :mod:`mpchgg_jax.sweeps.evaluation` (an alias: the same module)."""
import sys

from mpchgg_jax.sweeps import evaluation as _module

sys.modules[__name__] = _module
