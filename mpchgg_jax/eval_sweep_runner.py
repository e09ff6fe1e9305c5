"""The old name of :mod:`mpchgg_jax.sweeps.eval_runner` (an alias: the same module)."""
import sys

from mpchgg_jax.sweeps import eval_runner as _module

sys.modules[__name__] = _module
