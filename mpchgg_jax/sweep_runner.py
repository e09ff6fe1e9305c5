"""The old name of :mod:`mpchgg_jax.sweeps.runner` (an alias: the same module)."""
import sys

from mpchgg_jax.sweeps import runner as _module

sys.modules[__name__] = _module
